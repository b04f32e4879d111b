"""example-robot-data arms load and their dynamics pass the same independent checks.

Each arm takes about a second to load, so each is built once (``ur5_arm`` per session,
the others per module).  References: M from CRBA against M assembled column by column
from RNEA (another algorithm), ABA ∘ RNEA = identity, M⁻¹ M = I, and the ABA
derivatives against five-point central finite differences.
"""

import pickle

import numpy as np
import pytest
from helpers import fd_jacobian

from dsmc_pin import Arm, JointFriction, example_robot_names

TOL = 1e-10
PANDA_FINGERS = ["panda_finger_joint1", "panda_finger_joint2"]


@pytest.fixture(scope="module")
def panda_arm():
    return Arm.from_example_robot_data("panda", locked_joints=PANDA_FINGERS)


@pytest.fixture(scope="module")
def double_pendulum_arm():
    return Arm.from_example_robot_data("double_pendulum")


ROBOTS = {"ur5": 6, "panda": 7, "double_pendulum": 2}


# The Panda (7 joints, about 2 s to load) runs with the slow tests; the UR5 and the double
# pendulum keep every check in the default run.
@pytest.fixture(params=[p if p != "panda" else pytest.param(p, marks=pytest.mark.slow) for p in sorted(ROBOTS)])
def robot(request):
    fixture = {"ur5": "ur5_arm", "panda": "panda_arm", "double_pendulum": "double_pendulum_arm"}
    return request.param, request.getfixturevalue(fixture[request.param])


def random_states(arm, seed, count):
    """Configurations inside the joint limits (or in [-π, π] where none are given)."""
    rng = np.random.default_rng(seed)
    lo, hi = arm.lower_limits, arm.upper_limits
    bounded = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
    lo = np.where(bounded, np.maximum(lo, -np.pi), -np.pi)
    hi = np.where(bounded, np.minimum(hi, np.pi), np.pi)
    for _ in range(count):
        yield (rng.uniform(lo, hi), rng.uniform(-1.5, 1.5, arm.n),
               rng.uniform(-3.0, 3.0, arm.n), rng.uniform(-5.0, 5.0, arm.n))


def test_names_are_listed():
    names = example_robot_names()
    assert {"ur5", "panda", "double_pendulum"} <= set(names)
    assert names == sorted(names)


def test_arm_loads_with_scalar_joints(robot):
    name, arm = robot
    assert arm.n == ROBOTS[name] == arm.model.nq == arm.model.nv
    assert len(arm.joint_names) == arm.n
    assert arm.source.kind == "example-robot-data" and arm.source.name == name
    np.testing.assert_allclose(arm.gravity, [0.0, 0.0, -9.81], rtol=0, atol=0)


@pytest.mark.slow
def test_panda_fingers_are_locked(panda_arm):
    assert panda_arm.n == 7
    assert not set(PANDA_FINGERS) & set(panda_arm.joint_names)
    assert [name for name, _ in panda_arm.source.locked_joints] == PANDA_FINGERS


def test_aba_inverts_rnea(robot):
    _, arm = robot
    for q, v, a, _ in random_states(arm, 1, 20):
        tau = arm.inverse_dynamics(q, v, a)
        np.testing.assert_allclose(arm.forward_dynamics(q, v, tau), a, rtol=0, atol=TOL)


def test_mass_matrix_symmetric_positive_definite(robot):
    _, arm = robot
    for q, _, _, _ in random_states(arm, 2, 20):
        M = arm.mass_matrix(q)
        # Column i of M is RNEA(q, 0, e_i) − G(q): a second algorithm, and its result
        # is symmetric only because the physics is (CRBA's is symmetrised by copying).
        G = arm.gravity_torque(q)
        M_rnea = np.array([arm.inverse_dynamics(q, np.zeros(arm.n), e) - G for e in np.eye(arm.n)]).T
        np.testing.assert_allclose(M_rnea, M, rtol=0, atol=TOL)
        np.testing.assert_allclose(M_rnea, M_rnea.T, rtol=0, atol=TOL)
        assert np.linalg.eigvalsh(M).min() > 0
        np.linalg.cholesky(M)
        np.testing.assert_allclose(arm.inverse_mass_matrix(q) @ M, np.eye(arm.n), rtol=0, atol=TOL)


def test_bias_and_gravity_agree_with_rnea(robot):
    _, arm = robot
    zero = np.zeros(arm.n)
    for q, v, _, _ in random_states(arm, 3, 20):
        np.testing.assert_allclose(arm.bias(q, v), arm.inverse_dynamics(q, v, zero), rtol=0, atol=TOL)
        np.testing.assert_allclose(arm.gravity_torque(q), arm.inverse_dynamics(q, zero, zero), rtol=0, atol=TOL)


@pytest.mark.parametrize("with_friction", [False, True], ids=["no-friction", "friction"])
def test_derivatives_match_finite_differences(robot, with_friction):
    _, base = robot
    arm = base
    if with_friction:
        fr = JointFriction(np.linspace(0.1, 0.4, base.n), np.linspace(0.3, 0.1, base.n), coulomb_velocity=0.5)
        arm = base.with_friction(fr)
    for q, v, _, tau in random_states(arm, 4, 4):
        dq, dv, dtau = arm.forward_dynamics_derivatives(q, v, tau)
        acc = arm.forward_dynamics(q, v, tau)
        # Rounding in the stencil grows with |q̈| (≈ eps·|q̈|/h), so the tolerance is
        # scaled by the size of the accelerations, never below TOL.
        tol = TOL * max(1.0, np.abs(acc).max())
        # A smaller step in q: the Panda's light wrist makes q̈(q) vary on short scales.
        Jq = fd_jacobian(lambda x, v=v, tau=tau: arm.forward_dynamics(x, v, tau), q, h=3e-4)
        np.testing.assert_allclose(dq, Jq, rtol=0, atol=tol)
        np.testing.assert_allclose(dv, fd_jacobian(lambda x, q=q, tau=tau: arm.forward_dynamics(q, x, tau), v),
                                   rtol=0, atol=tol)
        np.testing.assert_allclose(dtau, fd_jacobian(lambda x, q=q, v=v: arm.forward_dynamics(q, v, x), tau),
                                   rtol=0, atol=tol)


@pytest.mark.slow
def test_pickled_panda_keeps_locked_joints(panda_arm):
    other = pickle.loads(pickle.dumps(panda_arm))
    assert other.n == 7 and other.joint_names == panda_arm.joint_names
    assert other.source == panda_arm.source
    for q, v, _, _ in random_states(panda_arm, 5, 10):
        np.testing.assert_allclose(other.mass_matrix(q), panda_arm.mass_matrix(q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(other.bias(q, v), panda_arm.bias(q, v), rtol=0, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("locked, value", [(["wrist_3_joint"], 0.0), ({"elbow_joint": 0.4}, 0.4),
                                           ({"elbow_joint": None}, 0.0)],
                         ids=["list", "mapping", "mapping-none"])
def test_locked_joints_through_a_scenario_arm_table(ur5_arm, locked, value):
    """Issue 11 item 10: ``locked_joints = ["wrist_3_joint"]`` (the list form: lock at the
    robot's reference posture, UR5's q0 = 0) used to fail with "float() argument must be ...
    not 'NoneType'".  Reference: the full UR5's M with the locked row and column removed."""
    from dsmc_pin.scenarios import build_arm

    arm = build_arm({"kind": "example-robot-data", "name": "ur5", "locked_joints": locked})
    name = next(iter(locked))
    k = ur5_arm.joint_names.index(name)
    assert arm.n == 5 and name not in arm.joint_names
    assert arm.source.locked_joints == ((name, value),)
    keep = [i for i in range(6) if i != k]
    for q, _, _, _ in random_states(arm, 7, 5):
        q_full = np.insert(q, k, value)
        np.testing.assert_allclose(arm.mass_matrix(q), ur5_arm.mass_matrix(q_full)[np.ix_(keep, keep)],
                                   rtol=0, atol=TOL)
    # it travels: the source (with the resolved value) rebuilds the same arm
    other = pickle.loads(pickle.dumps(arm))
    assert other.source == arm.source and other.joint_names == arm.joint_names


@pytest.mark.slow
def test_floating_base_ur5_reduces_to_the_fixed_one_under_a_heavy_base(ur5_arm):
    """The same robot by name on a free-floating base: H* → M as the base mass grows."""
    heavy = Arm.from_example_robot_data("ur5", base="free-floating", base_mass=1e12, base_inertia=[1e12] * 3)
    fixed0 = Arm.from_example_robot_data("ur5", gravity=[0.0, 0.0, 0.0])
    assert heavy.joint_names == ur5_arm.joint_names and heavy.name == "space-ur5"
    for q, v, _, _ in random_states(ur5_arm, 8, 5):
        np.testing.assert_allclose(heavy.mass_matrix(q), fixed0.mass_matrix(q), rtol=0, atol=1e-9)
        np.testing.assert_allclose(heavy.bias(q, v), fixed0.bias(q, v), rtol=0, atol=1e-9)
