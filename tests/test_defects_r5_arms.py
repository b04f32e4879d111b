"""Issue 22's arm-loading items (7, 8, 11, 16, 17, 19), issue 21's arm import circle and
the start-up cost of loading a URDF.  Each test failed on the code before its fix.

Bad URDFs are written into ``tmp_path`` from the bundled paper arm, one change each.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

import dsmc_pin
from dsmc_pin import Arm, DimensionError, DsmcError, JointFriction, ModelError, ModelFileError

sys.path.insert(0, str(Path(__file__).parent))
from helpers import synthetic_result  # noqa: E402

PACKAGE = Path(dsmc_pin.__file__).resolve().parent
PAPER = Path(dsmc_pin.PAPER_URDF).read_text(encoding="utf-8")

# The paper arm's link2 visual (a cylinder) and link1 visual, to be replaced by meshes.
LINK2_CYLINDER = '<geometry><cylinder radius="0.03" length="1.0"/></geometry>'
LINK1_CYLINDER = '<geometry><cylinder radius="0.04" length="1.0"/></geometry>'
JOINT2_LIMIT = '<limit lower="-3.14159265" upper="3.14159265" effort="100" velocity="15"/>'


def paper_variant(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / f"{name}.urdf"
    path.write_text(text, encoding="utf-8")
    return path


def with_third_link(joint_extra: str = "", joint_type: str = "revolute") -> str:
    """The paper arm with a light third link on joint3 (``joint_extra`` inside <joint>)."""
    third = f"""
  <joint name="joint3" type="{joint_type}">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="1.0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-1" upper="1" effort="50" velocity="5"/>
    {joint_extra}
  </joint>
  <link name="link3">
    <inertial>
      <origin xyz="0.25 0 0"/><mass value="0.5"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>
    </inertial>
  </link>
</robot>"""
    i = PAPER.rfind("</robot>")
    return PAPER[:i] + third


def raised(excinfo, builtin) -> str:
    assert isinstance(excinfo.value, DsmcError) and isinstance(excinfo.value, builtin)
    return str(excinfo.value)


# ----------------------------------------------------------------------------- 7: mimic joints
MIMIC = '<mimic joint="joint2" multiplier="0.5" offset="0.1"/>'


def test_a_mimic_joint_is_refused_naming_it_and_its_leader(tmp_path):
    path = paper_variant(tmp_path, "mimic", with_third_link(MIMIC))
    with pytest.raises(ModelError) as ei:
        Arm.from_urdf(path)
    msg = raised(ei, ValueError)
    assert "'joint3'" in msg and "'joint2'" in msg and "mimic" in msg
    assert "0.5" in msg and "locked_joints" in msg


def test_a_locked_mimic_joint_is_held_and_the_arm_loads(tmp_path):
    path = paper_variant(tmp_path, "mimic", with_third_link(MIMIC))
    arm = Arm.from_urdf(path, locked_joints=["joint3"])
    assert arm.n == 2 and arm.joint_names == ["joint1", "joint2"]


def test_locking_only_the_leader_leaves_the_mimic_joint_refused(tmp_path):
    path = paper_variant(tmp_path, "mimic", with_third_link(MIMIC))
    with pytest.raises(ModelError) as ei:
        Arm.from_urdf(path, locked_joints=["joint2"])
    assert "'joint3'" in raised(ei, ValueError)


def test_the_pandas_mimic_finger_must_be_locked():
    with pytest.raises(ModelError) as ei:
        Arm.from_example_robot_data("panda", locked_joints=["panda_finger_joint1"])
    msg = raised(ei, ValueError)
    assert "'panda_finger_joint2'" in msg and "'panda_finger_joint1'" in msg


# ----------------------------------------------------------------------------- 8: missing meshes
@pytest.mark.parametrize("filename", ["meshes/not_here.stl", "/no/such/folder/not_here.stl",
                                      "package://nopkg/meshes/not_here.stl"],
                         ids=["relative", "absolute", "package"])
def test_a_missing_mesh_warns_once_at_load_and_the_arm_runs(tmp_path, filename):
    path = paper_variant(tmp_path, "missing_mesh",
                         PAPER.replace(LINK2_CYLINDER, f'<geometry><mesh filename="{filename}"/></geometry>', 1))
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        arm = Arm.from_urdf(path, package_dirs=[pkg], gravity=[0, 0, -9.8])
        _ = arm.visual_model          # building the geometry later does not warn again
    mesh_warnings = [w for w in caught if "not_here.stl" in str(w.message)]
    assert len(mesh_warnings) == 1, [str(w.message) for w in caught]
    msg = str(mesh_warnings[0].message)
    assert "'link2'" in msg and filename in msg and str(pkg) in msg
    looked_for = {"meshes/not_here.stl": pkg / "meshes" / "not_here.stl",     # under each folder
                  "/no/such/folder/not_here.stl": Path(filename),               # as written
                  "package://nopkg/meshes/not_here.stl": pkg / "nopkg" / "meshes" / "not_here.stl"}[filename]
    assert repr(str(looked_for)) in msg
    # The dynamics do not need meshes: the arm is the paper's.
    q, v, tau = np.array([0.3, -0.5]), np.array([0.1, 0.2]), np.array([1.0, -2.0])
    np.testing.assert_array_equal(arm.forward_dynamics(q, v, tau), Arm.paper().forward_dynamics(q, v, tau))


def test_the_replay_draws_the_other_links_and_names_the_one_it_could_not(tmp_path):
    from dsmc_pin.viz import export_html
    from dsmc_pin.viz.html import read_html_scene

    missing = '<geometry><mesh filename="meshes/not_here.stl"/></geometry>'
    path = paper_variant(tmp_path, "missing_mesh", PAPER.replace(LINK2_CYLINDER, missing, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        arm = Arm.from_urdf(path)
    page = export_html(synthetic_result(arm), tmp_path / "replay.html", arm=arm)
    cmds, overlay = read_html_scene(page)
    run = overlay["runs"][0]
    assert run["stick_figure"] is False            # link1 and the base keep their URDF visuals
    assert [u["link"] for u in run["undrawn"]] == ["link2"]
    assert "not_here.stl" in run["undrawn"][0]["reason"]
    drawn = {c["path"] for c in cmds if c["type"] == "set_object" and "/robot/" in c["path"]}
    assert any("link1" in p for p in drawn)


def test_mesh_found_next_to_the_urdf_is_drawn(tmp_path):
    """A relative mesh path is looked for in the URDF's own folder too (after package_dirs):
    no warning, and the geometry is the mesh."""
    trimesh = pytest.importorskip("trimesh")
    (tmp_path / "meshes").mkdir()
    trimesh.creation.box((0.1, 0.1, 0.1)).export(tmp_path / "meshes" / "box.stl")
    path = paper_variant(tmp_path, "mesh_here",
                         PAPER.replace(LINK2_CYLINDER, '<geometry><mesh filename="meshes/box.stl"/></geometry>', 1))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        arm = Arm.from_urdf(path)
        meshes = [g.meshPath for g in arm.visual_model.geometryObjects if g.meshPath.endswith(".stl")]
    assert meshes == [str(tmp_path / "meshes" / "box.stl")] and arm.geometry_error is None


# ----------------------------------------------------------------------------- 11: scalar friction
def test_a_scalar_friction_applies_to_every_joint():
    one = Arm.paper(friction=JointFriction(0.2, 0.05))
    each = Arm.paper(friction=JointFriction([0.2, 0.2], [0.05, 0.05]))
    assert one.friction.viscous.tolist() == [0.2, 0.2] and one.friction.coulomb.tolist() == [0.05, 0.05]
    assert one.source == each.source
    q, v, tau = np.array([0.3, -0.5]), np.array([0.1, 0.2]), np.array([1.0, -2.0])
    np.testing.assert_array_equal(one.forward_dynamics(q, v, tau), each.forward_dynamics(q, v, tau))
    mixed = Arm.paper(friction=JointFriction(0.2, [0.05, 0.01]))
    assert mixed.friction.viscous.tolist() == [0.2, 0.2] and mixed.friction.coulomb.tolist() == [0.05, 0.01]
    space = Arm.paper(friction=JointFriction(0.2, 0.0), base="free-floating", base_mass=50.0,
                      base_inertia=[8.0, 8.0, 8.0])
    assert space.friction.viscous.tolist() == [0.2, 0.2]
    assert Arm.paper().with_friction(JointFriction(0.3, 0.0)).friction.viscous.tolist() == [0.3, 0.3]


def test_a_scalar_friction_in_a_scenario_table():
    from dsmc_pin.scenarios import build_arm

    arm = build_arm({"kind": "paper", "friction": {"viscous": 0.2, "coulomb": 0.05}})
    assert arm.friction.viscous.tolist() == [0.2, 0.2] and arm.friction.coulomb.tolist() == [0.05, 0.05]
    again = Arm.from_source(json.loads(json.dumps(arm.source.to_dict())))
    assert again.friction.viscous.tolist() == [0.2, 0.2]


def test_friction_of_another_length_is_still_refused():
    with pytest.raises(DimensionError) as ei:
        Arm.paper(friction=JointFriction([0.1, 0.2, 0.3], [0.0, 0.0, 0.0]))
    msg = raised(ei, ValueError)
    assert "3 joints" in msg and "has 2" in msg and "one number" in msg


# ----------------------------------------------------------------------------- 17: parser reasons
BAD_URDFS = {
    "two_roots": (PAPER.replace("</robot>", '<link name="orphan"/>\n</robot>'),
                  "Two root links found: [base_link] and [orphan]"),
    "no_limit": (PAPER.replace(JOINT2_LIMIT, ""), "Joint [joint2] is of type REVOLUTE but it does not specify limits"),
    "duplicate_link": (PAPER.replace('<link name="link2">', '<link name="link1">')
                       .replace('<child link="link2"/>', '<child link="link1"/>'), "link 'link1' is not unique"),
    "duplicate_joint": (PAPER.replace('<joint name="joint2"', '<joint name="joint1"'), "joint 'joint1' is not unique"),
}


@pytest.mark.parametrize("case", sorted(BAD_URDFS))
def test_the_parsers_reason_is_in_the_message_and_not_on_stderr(tmp_path, capfd, case):
    text, reason = BAD_URDFS[case]
    path = paper_variant(tmp_path, case, text)
    with pytest.raises(ModelError) as ei:
        Arm.from_urdf(path)
    msg = raised(ei, ValueError)
    assert reason in msg and str(path) in msg
    assert "/project/" not in msg and "at line" not in msg      # the parser's source locations are dropped
    out, err = capfd.readouterr()
    assert err == "" and out == ""


def test_a_valid_urdf_lets_stderr_through(tmp_path, capfd):
    Arm.from_urdf(dsmc_pin.PAPER_URDF)
    assert capfd.readouterr().err == ""


# ----------------------------------------------------------------------------- 16: not a file
def test_a_urdf_path_that_is_a_folder(tmp_path):
    with pytest.raises(ModelFileError) as ei:
        Arm.from_urdf(tmp_path)
    msg = raised(ei, ModelError)
    assert str(tmp_path) in msg and "is a directory" in msg and "expected a URDF file" in msg
    assert "not found" not in msg


def test_a_urdf_path_that_is_a_device():
    with pytest.raises(ModelFileError) as ei:
        Arm.from_urdf("/dev/null")
    msg = raised(ei, ModelError)
    assert "'/dev/null'" in msg and "character device" in msg and "expected a URDF file" in msg


def test_a_package_dir_that_is_a_file():
    with pytest.raises(ModelFileError) as ei:
        Arm.from_urdf(dsmc_pin.PAPER_URDF, package_dirs=[dsmc_pin.PAPER_URDF])
    msg = raised(ei, ModelError)
    assert "is a file" in msg and "expected a folder" in msg


# ----------------------------------------------------------------------------- 19: joint units
def test_joint_units_follow_the_joint_type(tmp_path):
    assert Arm.paper().joint_units == ("rad", "rad")
    slider = paper_variant(tmp_path, "prismatic", with_third_link(joint_type="prismatic"))
    arm = Arm.from_urdf(slider)
    assert arm.joint_units == ("rad", "rad", "m")
    assert Arm.from_urdf(slider, locked_joints=["joint1"]).joint_units == ("rad", "m")
    space = Arm.from_urdf(slider, base="free-floating", base_mass=10.0, base_inertia=[1.0, 1.0, 1.0])
    assert space.joint_units == ("rad", "rad", "m")


# ----------------------------------------------------------------------------- the import circle
def _imports(path: Path) -> set[str]:
    """dsmc_pin modules imported anywhere in ``path`` (functions included), as module names."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    here = "dsmc_pin." + ".".join(path.relative_to(PACKAGE).with_suffix("").parts)
    parent = here.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = parent.rsplit(".", node.level - 1)[0] if node.level > 1 else parent
                mod = f"{base}.{node.module}" if node.module else base
                names = [f"{mod}.{a.name}" for a in node.names] if not node.module else []
                out |= {mod, *names}
            elif node.module and node.module.startswith("dsmc_pin"):
                out.add(node.module)
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("dsmc_pin")}
    return out


def test_no_import_circle_among_the_arm_modules():
    modules = {"dsmc_pin." + p.stem: p for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    graph = {m: {i for i in _imports(p) if i in modules and i != m} for m, p in modules.items()}
    arm_modules = {m for m in modules if "arm" in m or m.endswith((".floating", ".urdf", ".friction"))}

    def reaches(a, b, seen=()):
        return any(n == b or (n not in seen and reaches(n, b, (*seen, n))) for n in graph[a])

    circles = sorted(m for m in arm_modules if reaches(m, m))
    assert not circles, {m: sorted(graph[m]) for m in circles}
    assert "dsmc_pin.floating" not in graph["dsmc_pin.arm"]


def test_the_floating_arm_is_built_by_the_shared_constructor():
    from dsmc_pin.floating import FloatingBaseArm

    assert "__init__" not in vars(FloatingBaseArm)
    arm = Arm.paper(base="free-floating", base_mass=50.0, base_inertia=[8.0, 8.0, 8.0])
    assert type(arm) is FloatingBaseArm and isinstance(arm, Arm)
    assert type(Arm.paper()) is Arm


# ----------------------------------------------------------------------------- start-up
def _child(code: str) -> str:
    """Run ``code`` in a fresh interpreter outside the repository (its source tree would
    shadow the installed package) and return its stdout."""
    out = subprocess.run([sys.executable, "-c", code], cwd="/",
                         capture_output=True, text=True, timeout=120, check=True)
    return out.stdout


def test_loading_a_urdf_imports_no_mesh_or_robot_library():
    code = ("import sys, dsmc_pin\n"
            "a = dsmc_pin.Arm.paper()\n"
            f"b = dsmc_pin.Arm.from_urdf({str(dsmc_pin.PAPER_URDF)!r}, locked_joints=['joint2'])\n"
            "print(sorted(m for m in ('yourdfpy', 'trimesh', 'example_robot_data', 'scipy', 'networkx')"
            " if m in sys.modules))")
    assert _child(code).strip() == "[]"


def test_geometry_is_built_when_first_used(monkeypatch):
    calls = []
    real = pin.buildGeomFromUrdf
    monkeypatch.setattr(pin, "buildGeomFromUrdf", lambda *a, **k: calls.append(a[2]) or real(*a, **k))
    path = str(dsmc_pin.PAPER_URDF)
    expected = real(pin.buildModelFromUrdf(path), path, pin.GeometryType.VISUAL).ngeoms
    arm = Arm.paper()
    assert calls == []
    assert arm.visual_model.ngeoms == expected and arm.collision_model is not None
    assert sorted(map(str, calls)) == ["COLLISION", "VISUAL"]
    copy = arm.with_scaled_masses(1.1)
    assert copy.visual_model is arm.visual_model and len(calls) == 2


def test_example_robot_data_paths_and_posture_without_building_the_loaders_robot(monkeypatch):
    from example_robot_data.robots_loader import ROBOTS
    from example_robot_data.utils import RobotLoader

    loader = ROBOTS["double_pendulum"]()          # the reference, built the loader's way
    monkeypatch.setattr(RobotLoader, "__init__", lambda *a, **k: pytest.fail("the loader's robot was built"))
    arm = Arm.from_example_robot_data("double_pendulum")
    assert arm.urdf_path == Path(loader.df_path).resolve()
    mp = Path(loader.model_path).resolve()
    assert arm.package_dirs == (str(mp), str(mp.parent), str(mp.parent.parent))
    ref = Arm.from_example_robot_data("double_pendulum", locked_joints=["joint2"])
    assert ref.source.locked_joints == (("joint2", float(loader.robot.q0[1])),)


def test_the_ur5_reference_posture_is_the_loaders():
    from example_robot_data.robots_loader import ROBOTS

    q0 = ROBOTS["ur5"]().robot.q0
    arm = Arm.from_example_robot_data("ur5", locked_joints=["wrist_3_joint", "elbow_joint"])
    assert dict(arm.source.locked_joints) == {"wrist_3_joint": float(q0[5]), "elbow_joint": float(q0[2])}


def test_the_dynamics_are_pinocchios_own_model_bit_for_bit():
    """The arm's model is the one Pinocchio builds from the URDF (reduced with or without
    geometry alike): the same M, h and ABA to the last bit."""
    arm = Arm.from_example_robot_data("ur5", locked_joints={"elbow_joint": 0.4})
    full = pin.buildModelFromUrdf(str(arm.urdf_path))
    q_ref = pin.neutral(full)
    q_ref[full.joints[full.getJointId("elbow_joint")].idx_q] = 0.4
    visual = pin.buildGeomFromUrdf(full, str(arm.urdf_path), pin.GeometryType.VISUAL,
                                   package_dirs=list(arm.package_dirs))
    ref, _ = pin.buildReducedModel(full, [visual], [full.getJointId("elbow_joint")], q_ref)
    assert ref == arm.model
    rng = np.random.default_rng(0)
    d = ref.createData()
    for _ in range(3):
        q, v, tau = rng.uniform(-1, 1, (3, 5))
        np.testing.assert_array_equal(arm.rnea_batch(q[None], v[None], tau[None])[0], pin.rnea(ref, d, q, v, tau))
        np.testing.assert_array_equal(arm.aba_batch(q[None], v[None], tau[None])[0],
                                      pin.aba(ref, d, q, v, tau, pin.Convention.WORLD))
