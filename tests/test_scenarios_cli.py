"""Scenario files, built-ins, the CLI, and the installed package's data."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dsmc_pin.errors import ScenarioError, UnknownNameError
from dsmc_pin.scenarios import BUILTIN_SCENARIOS, Scenario, builtin_scenario, load_scenario

TOML = """
name = "short"
duration = 1.0
dt = 0.001
q0 = [0.5, 0.0]
seed = 3

[arm]
kind = "paper"

[controller]
name = "dsmc"
gains = { lam_e = 6.0, rho1 = 50.0 }

[reference]
type = "sinusoid"
amplitude = [1.0, 1.0]
frequency = 3.141592653589793
phase = [1.5707963267948966, 0.0]

[disturbance]
type = "random"
std = 0.2
hold = 0.01

[sensor_noise]
q_std = 1e-5
v_std = 1e-4

[[faults]]
type = "stuck"
joint = "joint2"
onset = 0.6
torque = 1.0
"""


def test_toml_scenario_round_trip(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(TOML)
    sc = load_scenario(p)
    assert sc.name == "short" and sc.options().duration == 1.0
    plant, case, opts = sc.build()
    assert case.controller.params.lam_e.tolist() == [6.0, 6.0]
    assert case.faults[0].joint == 1
    r = sc.run()
    assert r.fault_active[:, 0].any() and not r.fault_active[r.t < 0.6, 0].any()
    np.testing.assert_array_equal(r.tau_applied[r.t >= 0.6, 1], 1.0)
    assert Scenario(sc.spec).key() == sc.key()          # the key depends on content only
    assert sc.with_changes({"controller.gains.rho1": 40.0}).key() != sc.key()


@pytest.mark.parametrize("patch,match", [
    ({"durattion": 1.0}, "unknown key 'durattion'"),
    ({"dt": "fast"}, "dt must be"),
    ({"duration": 0}, "duration must be"),
    ({"q0": [0.5]}, r"q0 must have shape \(2,\)"),
    ({"integrator": "verlet"}, "valid integrators"),
    ({"control_dt": 0.0015}, "integer multiple"),
    ({"controller": {"name": "lqr"}}, "unknown"),
    ({"controller": {"name": "dsmc", "gains": {"rho1": 0.0}}}, "rho1 must be > 0"),
    ({"arm": {"kind": "example-robot-data", "name": "not_a_robot"}}, "known robots"),
    ({"arm": {"kind": "paper", "mass": 2}}, "unknown key 'arm.mass'"),
    ({"reference": {"type": "spline"}}, "reference.type"),
    ({"disturbance": {"type": "paper", "scale": True}}, "boolean"),
    ({"faults": [{"type": "loss", "joint": 0, "onset": 0.5, "factor": 2.0}]}, r"\[0, 1\]"),
    ({"faults": [{"type": "loss", "joint": 7, "onset": 0.5, "factor": 0.5}]}, "joints 0..1"),
    ({"faults": [{"type": "loss", "joint": 0, "onset": 9.0, "factor": 0.5}]}, "outside the run"),
    ({"faults": [{"type": "loss", "joint": 0, "onset": 0.5, "fctor": 0.5}]}, "unknown key 'fctor'"),
])
def test_bad_scenarios_are_refused_before_running(patch, match):
    spec = {**builtin_scenario("paper-fault-free").spec, "duration": 2.0, **patch}
    with pytest.raises(ScenarioError, match=match):
        Scenario(spec)


def test_builtins_and_unknown_names():
    assert {"paper-fault-free", "paper-fault"} <= set(BUILTIN_SCENARIOS)
    sc = builtin_scenario("paper-fault")
    assert [f["onset"] for f in sc.spec["faults"]] == [25.0, 30.0]
    assert [f["factor"] for f in sc.spec["faults"]] == [0.5, 0.6]
    with pytest.raises(UnknownNameError, match="built-in"):
        load_scenario("paper-faults")
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario("missing.toml")


def test_malformed_toml(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("duration = [1.0\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(p)


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "dsmc_pin.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


@pytest.mark.slow
def test_cli_simulate_writes_result_metrics_and_plots(tmp_path):
    out = tmp_path / "run"
    p = _cli("simulate", "paper-fault-free", "--duration", "2.5", "--out", str(out))
    assert p.returncode == 0, p.stderr
    m = json.loads((out / "metrics.json").read_text())
    for key in ("rms_error", "max_abs_torque", "steady_max_error", "faults", "k_hat_final",
                "torque_total_variation", "diverged", "wall_time_s", "steps"):
        assert key in m, key
    assert m["steps"] == 2500 and len(m["rms_error"]) == 2
    assert (out / "result.npz").is_file()
    assert {"tracking.png", "error.png", "torque.png", "estimates.png"} <= {x.name for x in (out / "plots").iterdir()}


@pytest.mark.slow
def test_cli_bad_input_exits_2_with_a_message(tmp_path):
    p = _cli("simulate", "paper-fault", "--controller", "nope", "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "valid" in p.stderr and "Traceback" not in p.stderr
    p = _cli("simulate", "paper-fault", "--dt", "-1", "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "dt must be" in p.stderr


@pytest.mark.slow
def test_cli_diverging_run_exits_1_and_still_writes(tmp_path):
    out = tmp_path / "div"
    # The printed law with the paper's disturbance and adaptation leaves |q| < 1000 rad at ~12.7 s.
    p = _cli("simulate", "paper-fault-free", "--controller", "paper-printed", "--duration", "16",
             "--dt", "0.002", "--out", str(out), "--no-plots")
    m = json.loads((out / "metrics.json").read_text())
    assert p.returncode == 1 and "DIVERGED at t =" in p.stderr
    assert m["diverged"] is True and 5.0 < m["diverged_time"] < 16.0 and "q_max" in m["diverged_reason"]
    from dsmc_pin.results import load_result

    r = load_result(out / "result.npz")            # finite samples up to the divergence
    assert r.diverged and r.t[-1] < m["diverged_time"]


def test_bundled_urdf_is_in_the_installed_package():
    """After `pip install .` (CI), the URDF ships inside the package, not beside the sources."""
    import dsmc_pin

    assert dsmc_pin.PAPER_URDF.is_file() and dsmc_pin.PAPER_URDF.name == "two_link.urdf"
    pkg = Path(dsmc_pin.__file__).resolve().parent
    if (pkg.parent / "urdf" / "two_link.urdf").is_file():
        pytest.skip("dsmc_pin is imported from a source tree (editable); CI tests the installed wheel")
    assert dsmc_pin.PAPER_URDF.resolve() == pkg / "urdf_data" / "two_link.urdf"
