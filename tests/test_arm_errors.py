"""Bad inputs raise the package's own errors, whose messages name the bad value.

Every error is checked three ways: its dsmc-pin class, the built-in it also inherits
(so callers may catch either), and a message that names the offending value and what
is allowed.  Bad URDFs are written into ``tmp_path`` by the tests themselves.
"""

import math
import re

import numpy as np
import pytest

import dsmc_pin
from dsmc_pin import (
    Arm,
    DimensionError,
    DsmcError,
    JointFriction,
    ModelError,
    ModelFileError,
    ParameterError,
    UnknownNameError,
)
from dsmc_pin.urdf import write_scaled_urdf

# A two-link arm; {shoulder_type} and {fore_inertial} are varied to break it.
URDF_TEMPLATE = """<?xml version="1.0"?>
<robot name="test_arm">
  <link name="base"/>
  <joint name="shoulder" type="{shoulder_type}">
    <parent link="base"/><child link="upper"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3" upper="3" effort="10" velocity="5"/>
  </joint>
  <link name="upper">
    <inertial>
      <origin xyz="0.5 0 0"/><mass value="2.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.2" iyz="0" izz="0.2"/>
    </inertial>
  </link>
  <joint name="elbow" type="revolute">
    <parent link="upper"/><child link="fore"/>
    <origin xyz="1 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-3" upper="3" effort="10" velocity="5"/>
  </joint>
  <link name="fore">{fore_inertial}</link>
</robot>
"""
INERTIAL = ('<inertial><origin xyz="0.5 0 0"/><mass value="{mass}"/>'
            '<inertia ixx="{ixx}" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="{izz}"/></inertial>')


def write_urdf(tmp_path, name, shoulder_type="revolute", fore_inertial=None):
    if fore_inertial is None:
        fore_inertial = INERTIAL.format(mass=1.0, ixx=0.01, izz=0.1)
    path = tmp_path / f"{name}.urdf"
    path.write_text(URDF_TEMPLATE.format(shoulder_type=shoulder_type, fore_inertial=fore_inertial))
    return path


def raised(excinfo, builtin):
    """The error is a DsmcError and also the matching built-in."""
    assert isinstance(excinfo.value, DsmcError)
    assert isinstance(excinfo.value, builtin)
    return str(excinfo.value)


def test_template_urdf_is_valid(tmp_path):
    """The unbroken template loads, so each failure below is due to its one change."""
    arm = Arm.from_urdf(write_urdf(tmp_path, "good"))
    assert arm.n == 2 and arm.joint_names == ["shoulder", "elbow"]


# ---------------------------------------------------------------- files
def test_missing_file(tmp_path):
    path = tmp_path / "nowhere.urdf"
    with pytest.raises(ModelFileError) as ei:
        Arm.from_urdf(path)
    msg = raised(ei, FileNotFoundError)
    assert isinstance(ei.value, ModelError) and isinstance(ei.value, ValueError)
    assert str(path) in msg and "not found" in msg


def test_missing_package_dir(tmp_path):
    with pytest.raises(ModelFileError) as ei:
        Arm.from_urdf(dsmc_pin.PAPER_URDF, package_dirs=[tmp_path / "no_meshes"])
    assert "no_meshes" in raised(ei, FileNotFoundError)


def test_malformed_xml(tmp_path):
    path = tmp_path / "broken.urdf"
    path.write_text('<robot name="x"><link name="a">')
    with pytest.raises(ModelError) as ei:
        Arm.from_urdf(path)
    msg = raised(ei, ValueError)
    assert not isinstance(ei.value, ModelFileError)
    assert "broken.urdf" in msg and "not well-formed XML" in msg


def test_wrong_root_element(tmp_path):
    path = tmp_path / "sdf.urdf"
    path.write_text('<?xml version="1.0"?><sdf version="1.6"><model name="m"/></sdf>')
    with pytest.raises(ModelError) as ei:
        Arm.from_urdf(path)
    msg = raised(ei, ValueError)
    assert "<sdf>" in msg and "<robot>" in msg


# ---------------------------------------------------------------- physics of the file
def test_moving_link_without_inertial(tmp_path):
    with pytest.raises(ModelError) as ei:
        Arm.from_urdf(write_urdf(tmp_path, "no_inertial", fore_inertial=""))
    msg = raised(ei, ValueError)
    assert "'elbow'" in msg and "mass 0.0" in msg and "<inertial>" in msg and "> 0" in msg


def test_negative_mass(tmp_path):
    path = write_urdf(tmp_path, "negative", fore_inertial=INERTIAL.format(mass=-1.5, ixx=0.01, izz=0.1))
    with pytest.raises(ModelError) as ei:
        Arm.from_urdf(path)
    msg = raised(ei, ValueError)
    assert "'fore'" in msg and "-1.5" in msg and ">= 0" in msg


def test_inertia_violating_triangle_inequality(tmp_path):
    path = write_urdf(tmp_path, "triangle", fore_inertial=INERTIAL.format(mass=1.0, ixx=0.01, izz=0.5))
    with pytest.raises(ModelError) as ei:
        Arm.from_urdf(path)
    msg = raised(ei, ValueError)
    assert "'fore'" in msg and "triangle inequality" in msg


def test_continuous_joint_in_urdf_loads_as_its_revolute_twin(tmp_path):
    """A continuous joint (Pinocchio's JointModelRUB, nq = 2) is loaded as the revolute
    joint of the same axis without limits; the arm marks it (tests/test_continuous_joints.py
    checks the dynamics and the angle-difference error)."""
    arm = Arm.from_urdf(write_urdf(tmp_path, "continuous", shoulder_type="continuous"))
    assert arm.model.nq == arm.n and arm.continuous.tolist() == [name == "shoulder" for name in arm.joint_names]


def test_continuous_joints_in_example_robot():
    arm = Arm.from_example_robot_data("double_pendulum_continuous")
    twin = Arm.from_example_robot_data("double_pendulum")
    assert arm.continuous.all() and not twin.continuous.any() and arm.model.nq == 2
    q = np.array([0.7, -2.1])
    np.testing.assert_allclose(arm.mass_matrix(q), twin.mass_matrix(q), rtol=0, atol=1e-12)


def test_floating_base_example_robot():
    with pytest.raises(ModelError) as ei:
        Arm.from_example_robot_data("bolt")
    msg = raised(ei, ValueError)
    assert "'bolt'" in msg and "floating base" in msg


# ---------------------------------------------------------------- names
def test_unknown_example_robot():
    with pytest.raises(UnknownNameError) as ei:
        Arm.from_example_robot_data("ur55")
    msg = raised(ei, KeyError)
    assert "'ur55'" in msg and "'ur5'" in msg and "'panda'" in msg and "'double_pendulum'" in msg


@pytest.mark.parametrize("locked", [["elbow_joint"], {"elbow_joint": 0.3}], ids=["list", "mapping"])
def test_unknown_locked_joint_in_urdf(locked):
    with pytest.raises(UnknownNameError) as ei:
        Arm.from_urdf(dsmc_pin.PAPER_URDF, locked_joints=locked)
    msg = raised(ei, KeyError)
    assert "'elbow_joint'" in msg and "['joint1', 'joint2']" in msg


def test_unknown_locked_joint_in_example_robot():
    with pytest.raises(UnknownNameError) as ei:
        Arm.from_example_robot_data("double_pendulum", locked_joints=["finger"])
    msg = raised(ei, KeyError)
    assert "'finger'" in msg and "'joint1'" in msg and "'joint2'" in msg


def test_locked_joint_value_must_be_finite():
    with pytest.raises(ModelError) as ei:
        Arm.from_urdf(dsmc_pin.PAPER_URDF, locked_joints={"joint2": math.nan})
    msg = raised(ei, ValueError)
    assert "'joint2'" in msg and "finite" in msg


def test_unknown_end_effector_frame():
    with pytest.raises(UnknownNameError) as ei:
        Arm.from_urdf(dsmc_pin.PAPER_URDF, ee_frame="gripper")
    msg = raised(ei, KeyError)
    assert "'gripper'" in msg and "'tool'" in msg and "'link2'" in msg


def test_unknown_joint_index(paper_arm):
    for bad in ("elbow", 2, -1):
        with pytest.raises(UnknownNameError) as ei:
            paper_arm.joint_index(bad)
        msg = raised(ei, KeyError)
        assert repr(bad) in msg or str(bad) in msg
        assert "['joint1', 'joint2']" in msg
    assert paper_arm.joint_index("joint2") == paper_arm.joint_index(1) == 1


def test_unknown_source_kind():
    with pytest.raises(UnknownNameError) as ei:
        Arm.from_source({"kind": "mujoco"})
    msg = raised(ei, KeyError)
    assert "'mujoco'" in msg and "'paper'" in msg and "'example-robot-data'" in msg


# ---------------------------------------------------------------- gravity, friction, scale
@pytest.mark.parametrize("gravity, shape", [([0.0, -9.8], "(2,)"), ([[0.0, 0.0, -9.8]], "(1, 3)"),
                                            (9.8, "()")])
def test_gravity_of_wrong_shape(gravity, shape):
    for build in (lambda: Arm.paper(gravity=gravity),
                  lambda: Arm.from_urdf(dsmc_pin.PAPER_URDF, gravity=gravity)):
        with pytest.raises(DimensionError) as ei:
            build()
        msg = raised(ei, ValueError)
        assert "3-vector" in msg and shape in msg


def test_gravity_must_be_finite():
    with pytest.raises(DimensionError) as ei:
        Arm.paper(gravity=[0.0, 0.0, math.inf])
    msg = raised(ei, ValueError)
    assert "finite" in msg and "inf" in msg


def test_friction_of_wrong_size():
    with pytest.raises(DimensionError) as ei:
        Arm.paper(friction=JointFriction.none(3))
    msg = raised(ei, ValueError)
    assert "3 joints" in msg and "has 2" in msg


def test_negative_friction():
    with pytest.raises(ParameterError) as ei:
        JointFriction(viscous=[0.1, -0.2], coulomb=[0.0, 0.0])
    msg = raised(ei, ValueError)
    assert "viscous" in msg and "-0.2" in msg and ">= 0" in msg


@pytest.mark.parametrize("scale, shown", [(0.0, "0.0"), (-1.0, "-1.0"), ([1.0, -0.5], "-0.5"),
                                          (math.nan, "nan"), ([1.0, math.inf], "inf")])
def test_non_positive_mass_scale(paper_arm, tmp_path, scale, shown):
    with pytest.raises(ParameterError) as ei:
        paper_arm.with_scaled_masses(scale)
    msg = raised(ei, ValueError)
    assert shown in msg and "> 0" in msg
    if np.ndim(scale) == 0:  # the URDF route rejects the same factors with the same class
        with pytest.raises(ParameterError) as ei:
            write_scaled_urdf(dsmc_pin.PAPER_URDF, tmp_path / "s.urdf", scale)
        msg = raised(ei, ValueError)
        assert shown in msg and "> 0" in msg


def test_mass_scale_of_wrong_length(paper_arm):
    with pytest.raises(DimensionError) as ei:
        paper_arm.with_scaled_masses([1.0, 1.0, 1.0])
    msg = raised(ei, ValueError)
    assert "2 entries" in msg and "(3,)" in msg


# ---------------------------------------------------------------- dynamics arguments
METHODS = {
    "mass_matrix": ("q",),
    "inverse_mass_matrix": ("q",),
    "gravity_torque": ("q",),
    "g": ("q",),
    "end_effector_position": ("q",),
    "friction_torque": ("v",),
    "bias": ("q", "v"),
    "coriolis_matrix": ("q", "v"),
    "f": ("q", "v"),
    "inverse_dynamics": ("q", "v", "a"),
    "forward_dynamics": ("q", "v", "tau"),
    "forward_dynamics_derivatives": ("q", "v", "tau"),
}
CASES = [(m, i) for m, args in METHODS.items() for i in range(len(args))]


def _call(arm, method, args, bad_index, bad_value):
    values = [np.array([0.1, -0.2]) for _ in args]
    values[bad_index] = bad_value
    return getattr(arm, method)(*values)


@pytest.mark.parametrize("method, index", CASES, ids=[f"{m}-{METHODS[m][i]}" for m, i in CASES])
def test_wrong_length_arrays(paper_arm, method, index):
    args = METHODS[method]
    _call(paper_arm, method, args, index, [0.3, 0.4])  # the right length is accepted
    name = args[index]
    for bad, shape in (([0.1, 0.2, 0.3], "(3,)"), ([0.1], "(1,)"), ([[0.1], [0.2]], "(2, 1)"), (0.1, "()")):
        with pytest.raises(DimensionError) as ei:
            _call(paper_arm, method, args, index, bad)
        msg = raised(ei, ValueError)
        assert re.match(rf"{name} must have shape \(2,\)", msg), msg
        assert f"got {shape}" in msg


@pytest.mark.parametrize("method, index", CASES, ids=[f"{m}-{METHODS[m][i]}" for m, i in CASES])
def test_non_finite_arrays(paper_arm, method, index):
    args = METHODS[method]
    name = args[index]
    for bad, shown in (([0.1, math.nan], "nan"), ([-math.inf, 0.2], "-inf")):
        with pytest.raises(DimensionError) as ei:
            _call(paper_arm, method, args, index, bad)
        msg = raised(ei, ValueError)
        assert re.match(rf"{name} must be finite", msg), msg
        assert shown in msg


def test_error_hierarchy():
    pairs = [(dsmc_pin.ModelError, ValueError), (dsmc_pin.ModelFileError, FileNotFoundError),
             (dsmc_pin.ModelFileError, ModelError), (dsmc_pin.DimensionError, ValueError),
             (dsmc_pin.ParameterError, ValueError), (dsmc_pin.UnknownNameError, KeyError),
             (dsmc_pin.ScenarioError, ValueError), (dsmc_pin.ResultFileError, ValueError),
             (dsmc_pin.SimulationDiverged, ArithmeticError)]
    for cls, base in pairs:
        assert issubclass(cls, DsmcError) and issubclass(cls, base), (cls, base)
    # UnknownNameError prints its message, not KeyError's quoted repr.
    assert str(UnknownNameError("unknown joint 'x'; valid joints: ['a']")) == "unknown joint 'x'; valid joints: ['a']"


# ---------------------------------------------------------------- threads, locked values, base
@pytest.mark.parametrize("value", ["0", "-2", "abc", "1.5"])
def test_bad_thread_count(monkeypatch, value):
    from dsmc_pin.arm import default_threads

    monkeypatch.setenv("DSMC_PIN_THREADS", value)
    with pytest.raises(ParameterError) as ei:
        default_threads()
    msg = raised(ei, ValueError)
    assert "DSMC_PIN_THREADS" in msg and repr(value) in msg and ">= 1" in msg


def test_locked_joint_value_must_be_a_number():
    with pytest.raises(ModelError) as ei:
        Arm.from_urdf(dsmc_pin.PAPER_URDF, locked_joints={"joint2": "straight"})
    msg = raised(ei, ValueError)
    assert "'joint2'" in msg and "'straight'" in msg and "None" in msg


def test_paper_arm_refuses_locked_joints():
    with pytest.raises(ParameterError) as ei:
        Arm.from_source({"kind": "paper", "locked_joints": {"joint2": 0.0}})
    msg = raised(ei, ValueError)
    assert "locked_joints" in msg and "'urdf'" in msg


def test_unknown_base_kind():
    with pytest.raises(UnknownNameError) as ei:
        Arm.from_urdf(dsmc_pin.PAPER_URDF, base="orbit")
    msg = raised(ei, KeyError)
    assert "'orbit'" in msg and "['fixed', 'free-floating']" in msg
