"""The arm on a free-floating base: the reduced dynamics against independent references.

References, none of them the package's own output:

* the Schur complement H_mm − H_mb H_bb⁻¹ H_bm of Pinocchio's CRBA of the full
  free-flyer model, computed here at *random* base poses and with gravity on (the arm
  evaluates at the neutral pose in zero gravity: the two must agree);
* the kinetic energy of the full system (``computeKineticEnergy``, a forward pass over
  body velocities), which at zero momentum equals ½ q̇ᵀ H* q̇;
* the heavy-base limit: as the base mass m → ∞ the reduced model tends to the fixed-base
  arm, with the leading term m (H* − M) → −H_mb D H_bm, D = diag(1, 1, 1, 6, 6, 6) for a
  base cube of side 1 m (inertia m/6) with its COM at the base origin;
* MuJoCo, loading the same URDF with a free joint, integrating open-loop sinusoidal
  torques for 3 s with its own RK4;
* conservation laws: zero momentum and a fixed centre of mass, with the integration
  error shrinking at RK4's fourth order.

The full-state integrator used here is classical RK4 in the chart u ↦ Q0 ⊕ u (Pinocchio's
``integrate``), with u̇ = (∂(Q0 ⊕ u)/∂u)⁻¹ Vf from ``dIntegrate``: an ODE on a vector space,
so RK4 keeps its fourth order on SE(3).  (Stages written as Q0 ⊕ h·k_i without that
correction are only second order in the base position: 1.8e-8 m off a converged solution
after 3 s of the space-paper arm at 1 ms, against 4.6e-13 m with it; docs/floating_base.md.)
"""

import json
import pickle

import numpy as np
import pinocchio as pin
import pytest

import dsmc_pin
from dsmc_pin import (
    Arm,
    ArmSource,
    DsmcError,
    JointFriction,
    ModelError,
    ParameterError,
)
from dsmc_pin.errors import DimensionError, UnknownNameError
from dsmc_pin.floating import FloatingBaseArm, space_paper

TOL = 1e-10

# A 3-D arm with non-parallel axes, a base with products of inertia and an offset COM:
# nothing planar or symmetric that could hide a wrong term.
ARM3D_URDF = """<?xml version="1.0"?>
<robot name="arm3d">
  <link name="base">
    <inertial><origin xyz="0.05 -0.02 0.03"/><mass value="20"/>
      <inertia ixx="2.0" ixy="0.1" ixz="0.0" iyy="1.5" iyz="0.05" izz="1.8"/></inertial>
  </link>
  <joint name="yaw" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0.3 0 0.2"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="50" velocity="5"/></joint>
  <link name="l1"><inertial><origin xyz="0 0 0.2"/><mass value="3"/>
    <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.01"/></inertial></link>
  <joint name="pitch" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.4" rpy="0.3 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="50" velocity="5"/></joint>
  <link name="l2"><inertial><origin xyz="0.3 0 0"/><mass value="2"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.06"/></inertial></link>
  <joint name="roll" type="revolute"><parent link="l2"/><child link="l3"/>
    <origin xyz="0.6 0 0" rpy="0 0 0.2"/><axis xyz="1 0 0"/>
    <limit lower="-3" upper="3" effort="50" velocity="5"/></joint>
  <link name="l3"><inertial><origin xyz="0.1 0.05 0"/><mass value="1"/>
    <inertia ixx="0.01" ixy="0.001" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial></link>
</robot>
"""


@pytest.fixture(scope="module")
def space_arm() -> FloatingBaseArm:
    """The ``space-paper`` arm: the paper's two links on a 50 kg, 1 m uniform cube."""
    return space_paper()


@pytest.fixture(scope="module")
def arm3d_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("arm3d") / "arm3d.urdf"
    path.write_text(ARM3D_URDF)
    return path


@pytest.fixture(scope="module")
def arm3d(arm3d_path) -> FloatingBaseArm:
    return Arm.from_urdf(arm3d_path, base="free-floating")


@pytest.fixture(scope="module")
def space_ur5() -> FloatingBaseArm:
    return Arm.from_example_robot_data("ur5", base="free-floating", base_mass=80.0,
                                       base_inertia=[[8.0, 0.3, 0.0], [0.3, 9.0, 0.1], [0.0, 0.1, 7.0]],
                                       base_com=[0.02, -0.01, -0.1])


@pytest.fixture(params=["space-paper", "arm3d", "space-ur5"])
def farm(request):
    fixture = {"space-paper": "space_arm", "arm3d": "arm3d", "space-ur5": "space_ur5"}[request.param]
    return request.getfixturevalue(fixture)


def random_pose(rng) -> np.ndarray:
    quat = rng.normal(size=4)
    return np.r_[rng.uniform(-2, 2, 3), quat / np.linalg.norm(quat)]


def random_joint_states(arm, rng, count):
    for _ in range(count):
        yield (rng.uniform(-np.pi, np.pi, arm.n), rng.uniform(-2.0, 2.0, arm.n),
               rng.uniform(-4.0, 4.0, arm.n), rng.uniform(-20.0, 20.0, arm.n))


def full_model(arm, gravity=(0.0, 0.0, 0.0)):
    """An independent copy of the full model (its own data), with a chosen gravity."""
    m = pin.Model(arm.model)
    m.gravity.linear = np.asarray(gravity, dtype=float)
    return m, m.createData()


def blocks(model, data, Qf):
    H = pin.crba(model, data, Qf)
    H = np.triu(H) + np.triu(H, 1).T
    return H[:6, :6], H[:6, 6:], H[6:, :6], H[6:, 6:]


# ---------------------------------------------------------------- the reduced model (3)
@pytest.mark.slow
def test_reduced_inertia_is_the_schur_complement_of_crba(farm):
    rng = np.random.default_rng(1)
    model, data = full_model(farm, gravity=[0.3, -1.0, -9.81])
    for q, v, _, _ in random_joint_states(farm, rng, 20):
        Qf = np.r_[random_pose(rng), q]          # any base pose: H does not depend on it
        Hbb, Hbm, Hmb, Hmm = blocks(model, data, Qf)
        schur = Hmm - Hmb @ np.linalg.solve(Hbb, Hbm)
        scale = max(1.0, np.abs(schur).max())
        np.testing.assert_allclose(farm.mass_matrix(q), schur, rtol=0, atol=TOL * scale)
        np.testing.assert_allclose(farm.inverse_mass_matrix(q) @ schur, np.eye(farm.n), rtol=0, atol=1e-9)
        # and by a second algorithm: kinetic energy at zero momentum is ½ q̇ᵀ H* q̇
        Qz, Vz = farm.full_state(q, v, Qf[:7])
        T = pin.computeKineticEnergy(model, data, Qz, Vz)
        np.testing.assert_allclose(T, 0.5 * v @ schur @ v, rtol=1e-12, atol=1e-12)


def test_reduced_bias_from_full_rnea_at_any_pose_and_gravity(farm):
    """h* = h_m − H_mb H_bb⁻¹ h_b (zero-wrench base rows) at a random base pose, with
    gravity on, equals the arm's h* (neutral pose, zero gravity): uniform gravity and the
    base pose drop out.  gravity_torque is h*(q, 0) = 0."""
    rng = np.random.default_rng(2)
    model, data = full_model(farm, gravity=[0.3, -1.0, -9.81])
    for q, v, _, _ in random_joint_states(farm, rng, 20):
        Qf = np.r_[random_pose(rng), q]
        Hbb, Hbm, Hmb, _ = blocks(model, data, Qf)
        Vf = np.r_[-np.linalg.solve(Hbb, Hbm @ v), v]
        h = pin.nonLinearEffects(model, data, Qf, Vf)
        h_star = h[6:] - Hmb @ np.linalg.solve(Hbb, h[:6])
        scale = max(1.0, np.abs(h_star).max())
        np.testing.assert_allclose(farm.bias(q, v), h_star, rtol=0, atol=TOL * scale)
        np.testing.assert_allclose(farm.gravity_torque(q), np.zeros(farm.n), rtol=0, atol=1e-10)
    Q = rng.uniform(-1, 1, (4, farm.n))
    np.testing.assert_allclose(farm.gravity_torque(Q), np.zeros((4, farm.n)), rtol=0, atol=1e-10)


def test_heavy_base_tends_to_the_fixed_base_arm():
    """m → ∞: H* → M and h* → h of the fixed arm (zero gravity), with error ∝ 1/m.

    The coupling is physical, not round-off: at m = 1e9 kg (1 m cube) H* − M is 1.76e-7,
    exactly the closed-form leading term −H_mb D H_bm / m; 1e-9 is reached from ~2e11 kg.
    """
    fixed = Arm.paper(gravity=[0.0, 0.0, 0.0])
    rng = np.random.default_rng(3)
    D = np.diag([1.0, 1.0, 1.0, 6.0, 6.0, 6.0])          # m H_bb⁻¹ for the cube alone
    heavy = {m: space_paper(m) for m in (1e9, 1e12)}
    model, data = full_model(heavy[1e9])
    for q, v, _, _ in random_joint_states(fixed, rng, 10):
        _, Hbm, Hmb, _ = blocks(model, data, np.r_[0, 0, 0, 0, 0, 0, 1.0, q])
        # H_bm is the arm's alone (the base mass does not enter it)
        lead = -Hmb @ D @ Hbm
        d9 = heavy[1e9].mass_matrix(q) - fixed.mass_matrix(q)
        np.testing.assert_allclose(1e9 * d9, lead, rtol=0, atol=1e-4 * np.abs(lead).max())
        np.testing.assert_allclose(heavy[1e12].mass_matrix(q), fixed.mass_matrix(q), rtol=0, atol=1e-9)
        np.testing.assert_allclose(heavy[1e12].bias(q, v), fixed.bias(q, v), rtol=0, atol=1e-9)
        assert np.abs(heavy[1e9].bias(q, v) - fixed.bias(q, v)).max() < 1e-6


def test_zero_momentum_state(farm):
    rng = np.random.default_rng(4)
    for q, v, _, _ in random_joint_states(farm, rng, 10):
        pose = random_pose(rng)
        Qf, Vf = farm.full_state(q, v, pose)
        np.testing.assert_allclose(Qf[:7], pose, rtol=0, atol=1e-15)   # normalised: 1 ulp
        np.testing.assert_array_equal(farm.joint_part(Qf, Vf)[0], q)
        np.testing.assert_array_equal(farm.joint_part(Qf, Vf)[1], v)
        np.testing.assert_allclose(farm.momentum(Qf, Vf), np.zeros(6), rtol=0, atol=1e-12)
        # an independent measure: Σ m_i v_ci over the bodies (forward kinematics)
        model, data = full_model(farm)
        pin.forwardKinematics(model, data, Qf, Vf)
        L = sum(model.inertias[j].mass * (data.oMi[j].rotation @ (data.v[j].linear + np.cross(
            data.v[j].angular, model.inertias[j].lever))) for j in range(1, model.njoints))
        np.testing.assert_allclose(L, np.zeros(3), rtol=0, atol=1e-12)
    # a base moving alone carries momentum
    Qf, Vf = farm.full_state(np.zeros(farm.n), np.zeros(farm.n))
    Vf[0] = 1.0
    np.testing.assert_allclose(farm.momentum(Qf, Vf)[0], farm.total_mass, rtol=1e-12)


@pytest.mark.parametrize("batch", [1, 3, 40])
def test_rnea_and_aba_are_inverses_and_equal_the_full_aba(farm, batch):
    rng = np.random.default_rng(5 + batch)
    Q = rng.uniform(-np.pi, np.pi, (batch, farm.n))
    V = rng.uniform(-2.0, 2.0, (batch, farm.n))
    A = rng.uniform(-4.0, 4.0, (batch, farm.n))
    T = rng.uniform(-20.0, 20.0, (batch, farm.n))
    model, data = full_model(farm)
    for arm in (farm, farm.with_friction(JointFriction(np.full(farm.n, 0.3), np.full(farm.n, 0.2), 0.5))):
        for threads in (1, 2):
            tau = arm.rnea_batch(Q, V, A, threads=threads)
            np.testing.assert_allclose(arm.aba_batch(Q, V, tau, threads=threads), A, rtol=0,
                                       atol=TOL * max(1.0, np.abs(A).max()))
            acc = arm.aba_batch(Q, V, T, threads=threads)
            xmin = arm.minv_batch(Q, T, threads=threads)
            for i in range(batch):
                pose = random_pose(rng)
                Qf, Vf = arm.full_state(Q[i], V[i], pose)
                # the full model's ABA, zero base wrench, joint torques minus friction
                fric = arm.friction.torque(V[i])
                dv = pin.aba(model, data, Qf, Vf, np.r_[np.zeros(6), T[i] - fric])
                np.testing.assert_allclose(acc[i], dv[6:], rtol=0, atol=TOL * max(1.0, np.abs(dv).max()))
                np.testing.assert_allclose(arm.forward_dynamics_full(Qf, Vf, T[i]), dv, rtol=0,
                                           atol=TOL * max(1.0, np.abs(dv).max()))
                np.testing.assert_allclose(arm.forward_dynamics(Q[i], V[i], T[i]), acc[i], rtol=0, atol=TOL)
                np.testing.assert_allclose(arm.inverse_dynamics(Q[i], V[i], A[i]), tau[i], rtol=0,
                                           atol=TOL * max(1.0, np.abs(tau[i]).max()))
                np.testing.assert_allclose(xmin[i], np.linalg.solve(arm.mass_matrix(Q[i]), T[i]), rtol=0,
                                           atol=1e-9 * max(1.0, np.abs(xmin[i]).max()))
    # the fixed-base simulator's kernel runs the same reduced dynamics
    np.testing.assert_allclose(farm._forward_dynamics_kernel(batch)(Q, V, T) if batch > 1
                               else farm._forward_dynamics_kernel(1)(Q[0], V[0], T[0])[None],
                               farm.aba_batch(Q, V, T), rtol=0, atol=1e-12)
    Qf = np.stack([farm.full_state(Q[i], V[i])[0] for i in range(batch)])
    Vf = np.stack([farm.full_state(Q[i], V[i])[1] for i in range(batch)])
    dV = farm.forward_dynamics_full_batch(Qf, Vf, T, threads=2)
    np.testing.assert_allclose(dV[:, 6:], farm.aba_batch(Q, V, T), rtol=0, atol=1e-9)


# ---------------------------------------------------------------- integration on the manifold
def rk4_chart(arm, Q0, V0, tau, h):
    """One classical RK4 step in the chart u ↦ Q0 ⊕ u, written independently of the package:
    u̇ = dIntegrate(Q0, u)⁻¹ Vf, V̇f = ABA with zero base wrench (the torque held over the step)."""
    model, data = arm.model, arm.data
    full_tau = np.r_[np.zeros(6), tau]

    def F(u, V):
        Q = pin.integrate(model, Q0, u)
        J = pin.dIntegrate(model, Q0, u, pin.ARG1)
        return np.linalg.solve(J, V), pin.aba(model, data, Q, V, full_tau).copy()

    u0 = np.zeros(arm.nv)
    k1 = F(u0, V0)
    k2 = F(u0 + h / 2 * k1[0], V0 + h / 2 * k1[1])
    k3 = F(u0 + h / 2 * k2[0], V0 + h / 2 * k2[1])
    k4 = F(u0 + h * k3[0], V0 + h * k3[1])
    u = h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
    return pin.integrate(model, Q0, u), V0 + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])


def torques(t, n, amplitude=6.0):
    """Open-loop sinusoidal joint torques (N·m)."""
    k = np.arange(1, n + 1)
    return (amplitude / k) * np.sin((1.0 + k) * t + 0.3 * k)


def mujoco_free(path, base_mass=None, base_inertia=None):
    """MuJoCo's model of the same URDF with a free joint on the root, nothing else acting."""
    mujoco = pytest.importorskip("mujoco")
    spec = mujoco.MjSpec.from_file(str(path))
    body = spec.worldbody.first_body()
    body.add_freejoint()
    if base_mass is not None:
        body.mass, body.inertia, body.ipos, body.explicitinertial = base_mass, base_inertia, [0, 0, 0], True
    m = spec.compile()
    m.opt.gravity[:] = 0.0
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert not m.dof_armature.any() and not m.dof_damping.any() and not m.dof_frictionloss.any()
    return mujoco, m


@pytest.mark.parametrize("which, amplitude", [pytest.param("space-paper", 6.0, marks=pytest.mark.slow),
                                              ("arm3d", 0.6)])
@pytest.mark.slow
def test_open_loop_agrees_with_mujoco(which, amplitude, space_arm, arm3d, arm3d_path):
    """3 s of sinusoidal joint torques (held over each 1 ms step), zero gravity, from a moving
    zero-momentum state at a tilted base pose: base position, attitude and joint angles agree
    with MuJoCo to 1e-8.  MuJoCo runs its RK4 at a quarter of the step, so that its answer
    is a reference with a 256× smaller truncation error, not a copy of ours.  (Measured:
    6e-12 m, 5e-15, 3.2e-11 rad for the space-paper arm, whose joints reach 8.2 rad/s;
    3.9e-13 m, 1.6e-12, 6.9e-12 rad for the 3-D arm at 8.1 rad/s.  At the same step the two
    engines agree to 1e-13: they integrate in the same exponential chart.)"""
    if which == "space-paper":
        arm = space_arm
        mujoco, m = mujoco_free(dsmc_pin.PAPER_URDF, 50.0, [50.0 / 6] * 3)
        q0, v0 = np.array([0.3, -0.5]), np.array([0.4, 1.1])
        pose = np.r_[0.1, -0.2, 0.3, pin.Quaternion(pin.utils.rotate("y", 0.4)).coeffs()]
    else:
        arm = arm3d
        mujoco, m = mujoco_free(arm3d_path)
        q0, v0 = np.array([0.3, -0.5, 0.2]), np.array([0.4, 1.1, -0.7])
        pose = np.r_[0.1, -0.2, 0.3, pin.Quaternion(pin.rpy.rpyToMatrix(0.2, -0.3, 0.5)).coeffs()]
    dt, steps, sub = 1e-3, 3000, 4
    m.opt.timestep = dt / sub
    d = mujoco.MjData(m)
    Q, V = arm.full_state(q0, v0, pose)
    R = pin.XYZQUATToSE3(Q[:7]).rotation
    d.qpos[:] = np.r_[Q[:3], Q[6], Q[3:6], Q[7:]]             # MuJoCo: quaternion (w, x, y, z)
    d.qvel[:] = np.r_[R @ V[:3], V[3:]]                        # MuJoCo: world-frame linear velocity
    for k in range(steps):
        tau = torques(k * dt, arm.n, amplitude)
        Q, V = rk4_chart(arm, Q, V, tau, dt)
        d.qfrc_applied[6:] = tau
        for _ in range(sub):
            mujoco.mj_step(m, d)
    quat_mj = np.r_[d.qpos[4:7], d.qpos[3]]
    quat_mj *= np.sign(quat_mj @ Q[3:7])
    assert np.abs(Q[7:]).max() > 3.0                          # the joints did move a lot
    assert np.linalg.norm(Q[:3] - pose[:3]) > 1e-3            # and so did the base
    np.testing.assert_allclose(Q[:3], d.qpos[:3], rtol=0, atol=1e-8)
    np.testing.assert_allclose(Q[3:7], quat_mj, rtol=0, atol=1e-8)
    np.testing.assert_allclose(Q[7:], d.qpos[7:], rtol=0, atol=1e-8)


@pytest.mark.parametrize("which, amplitude", [("space-paper", 6.0), ("arm3d", 0.6)])
def test_momentum_and_com_conserved_at_fourth_order(which, amplitude, space_arm, arm3d):
    """1 s open loop from a moving state: |momentum| ≤ 1e-8 (N·s, N·m·s) and the COM moves
    ≤ 1e-8 m; the drift is RK4's truncation error, so it shrinks ~16× when the step is
    halved.  (Measured at 1 ms: 1.6e-12 and 7e-15 m for the space-paper arm, 1.1e-11 and
    3.4e-14 m for the 3-D arm, whose joints reach 7.3 rad/s.  With 10× the 3-D torques the
    joints spin at 76 rad/s and the drift at 1 ms is 6e-6: the step, not the model.)"""
    arm = space_arm if which == "space-paper" else arm3d
    q0, v0 = np.linspace(0.3, -0.5, arm.n), np.linspace(0.4, -0.7, arm.n)
    drift = {}
    for dt in (2e-3, 1e-3):
        Q, V = arm.full_state(q0, v0, np.r_[1.0, 2.0, 3.0, 0.0, 0.0, np.sin(0.3), np.cos(0.3)])
        c0 = arm.com(Q)
        worst_p = worst_c = 0.0
        for k in range(round(1.0 / dt)):
            Q, V = rk4_chart(arm, Q, V, torques(k * dt, arm.n, amplitude), dt)
            worst_p = max(worst_p, np.abs(arm.momentum(Q, V)).max())
            worst_c = max(worst_c, np.abs(arm.com(Q) - c0).max())
        drift[dt] = (worst_p, worst_c)
        assert abs(np.linalg.norm(Q[3:7]) - 1.0) < 1e-12
    assert drift[1e-3][0] <= 1e-8 and drift[1e-3][1] <= 1e-8, drift
    assert drift[2e-3][0] / drift[1e-3][0] > 10.0, drift


def test_integrate_difference_and_poses(space_arm):
    rng = np.random.default_rng(6)
    Q0, _ = space_arm.full_state([0.1, 0.2], [0.0, 0.0], random_pose(rng))
    dv = rng.normal(size=space_arm.nv)
    Q1 = space_arm.integrate(Q0, dv)
    np.testing.assert_allclose(space_arm.difference(Q0, Q1), dv, rtol=0, atol=1e-12)
    Qb = np.stack([Q0, Q1])
    np.testing.assert_allclose(space_arm.integrate_batch(Qb, np.stack([dv, -dv]))[0], Q1, rtol=0, atol=0)
    np.testing.assert_allclose(space_arm.difference(Qb, Qb), np.zeros((2, space_arm.nv)), rtol=0, atol=1e-12)
    # base pose and COM
    T = space_arm.base_pose(Q1)
    np.testing.assert_allclose(T[:3, 3], Q1[:3], rtol=0, atol=0)
    np.testing.assert_allclose(T[:3, :3], pin.Quaternion(Q1[3:7]).toRotationMatrix(), rtol=0, atol=1e-12)
    assert space_arm.base_pose(Qb).shape == (2, 4, 4) and space_arm.com(Qb).shape == (2, 3)
    # the base translated by 1 m along x moves the COM by 1 m
    Q2 = Q1.copy()
    Q2[0] += 1.0
    np.testing.assert_allclose(space_arm.com(Q2) - space_arm.com(Q1), [1.0, 0, 0], rtol=0, atol=1e-12)
    # a quarter turn about z
    Qz = np.r_[0.0, 0.0, 0.0, 0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4), 0.0, 0.0]
    np.testing.assert_allclose(space_arm.base_attitude_angle(Qz), np.pi / 2, rtol=0, atol=1e-12)


# ---------------------------------------------------------------- building, sources, the space-paper arm
def test_space_paper_arm(space_arm):
    assert space_arm.name == "space-paper" and space_arm.n == 2 and (space_arm.nq, space_arm.nv) == (9, 8)
    assert space_arm.joint_names == ["joint1", "joint2"]
    np.testing.assert_array_equal(space_arm.gravity, [0.0, 0.0, 0.0])
    np.testing.assert_allclose(space_arm.base_inertia, np.eye(3) * 50.0 / 6.0, rtol=0, atol=0)
    assert space_arm.base_mass == 50.0
    np.testing.assert_allclose(space_arm.total_mass, 50.0 + 2.6 + 1.74, rtol=1e-15)
    np.testing.assert_array_equal(space_arm.effort_limits, [150.0, 100.0])
    np.testing.assert_array_equal(space_arm.lower_limits, [-3.14159265, -3.14159265])
    # the reduced inertia is lighter than the fixed one (the base gives way), never heavier
    fixed = Arm.paper()
    for q in ([0.0, 0.0], [0.7, -1.2]):
        gap = np.linalg.eigvalsh(fixed.mass_matrix(q) - space_arm.mass_matrix(q))
        assert gap.min() > 0


def test_root_link_inertia_from_the_urdf_equals_given_values(space_arm, tmp_path):
    """The same base written into the URDF's root link, or given as base_mass/base_inertia."""
    text = dsmc_pin.PAPER_URDF.read_text().replace(
        '<link name="base_link">',
        '<link name="base_link"><inertial><origin xyz="0.1 0 -0.2"/><mass value="50"/>'
        '<inertia ixx="8.3" ixy="0.2" ixz="0" iyy="8.4" iyz="0" izz="8.2"/></inertial>', 1)
    path = tmp_path / "space.urdf"
    path.write_text(text)
    from_file = Arm.from_urdf(path, base="free-floating")
    given = Arm.paper(base="free-floating", base_mass=50.0, base_com=[0.1, 0.0, -0.2],
                      base_inertia=[[8.3, 0.2, 0.0], [0.2, 8.4, 0.0], [0.0, 0.0, 8.2]])
    replaced = Arm.from_urdf(path, base="free-floating", base_mass=50.0, base_inertia=[50 / 6] * 3,
                             base_com=[0, 0, 0])
    for q, v in (([0.2, -0.4], [1.0, -0.5]), ([1.5, 0.3], [-0.2, 0.9])):
        np.testing.assert_allclose(from_file.mass_matrix(q), given.mass_matrix(q), rtol=0, atol=1e-13)
        np.testing.assert_allclose(from_file.bias(q, v), given.bias(q, v), rtol=0, atol=1e-13)
        np.testing.assert_allclose(replaced.mass_matrix(q), space_arm.mass_matrix(q), rtol=0, atol=1e-13)
    # the fixed arm from the same file ignores the root link's inertia entirely
    np.testing.assert_allclose(Arm.from_urdf(path).mass_matrix([0.2, -0.4]),
                               Arm.from_urdf(dsmc_pin.PAPER_URDF).mass_matrix([0.2, -0.4]), rtol=0, atol=1e-13)


@pytest.mark.parametrize("variant", ["space-paper", pytest.param("ur5", marks=pytest.mark.slow), "friction-scaled",
                                     "gravity"])
def test_source_round_trips_pickle_and_json(variant, space_arm, space_ur5):
    arm = {"space-paper": space_arm, "ur5": space_ur5,
           "friction-scaled": space_arm.with_friction(JointFriction([0.1, 0.2], [0.3, 0.0])).with_scaled_masses(1.2),
           "gravity": Arm.paper(base="free-floating", base_mass=5.0, base_inertia=[1.0, 1.0, 1.0],
                                gravity=[0.0, 0.0, -9.81])}[variant]
    d = json.loads(json.dumps(arm.source.to_dict()))
    assert d["base"] == "free-floating"
    for other in (pickle.loads(pickle.dumps(arm)), Arm.from_source(d), Arm.from_source(ArmSource.from_dict(d))):
        assert isinstance(other, FloatingBaseArm)
        assert other.source == arm.source and other.name == arm.name and other.n == arm.n
        np.testing.assert_array_equal(other.gravity, arm.gravity)
        q, v = np.linspace(-0.5, 0.5, arm.n), np.linspace(1.0, -1.0, arm.n)
        np.testing.assert_allclose(other.mass_matrix(q), arm.mass_matrix(q), rtol=0, atol=1e-13)
        np.testing.assert_allclose(other.inverse_dynamics(q, v, v), arm.inverse_dynamics(q, v, v), rtol=0, atol=1e-12)
    # a fixed arm's dictionary has no base keys (campaign keys hashed from it are unchanged)
    assert "base" not in Arm.paper().source.to_dict()


@pytest.mark.slow
def test_locked_joint_on_a_floating_ur5(space_ur5):
    locked = Arm.from_example_robot_data("ur5", base="free-floating", base_mass=80.0,
                                         base_inertia=[8.0, 9.0, 7.0], locked_joints=["wrist_3_joint"])
    assert locked.n == 5 and "wrist_3_joint" not in locked.joint_names and locked.nq == 12
    assert locked.name == "space-ur5"


# ---------------------------------------------------------------- bad input
def _err(excinfo, builtin):
    assert isinstance(excinfo.value, DsmcError) and isinstance(excinfo.value, builtin)
    return str(excinfo.value)


@pytest.mark.parametrize("inertia, words", [
    ([0.0, 0.0, 0.0], "not positive definite"),
    ([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]], "not positive definite"),
    ([1.0, 1.0, 3.0], "triangle inequality"),
    ([[1.0, 0.5, 0], [0.0, 1.0, 0], [0, 0, 1.0]], "symmetric"),
    ([1.0, 2.0], "shape (2,)"),
    ([1.0, np.nan, 1.0], "finite"),
    ("heavy", "3×3"),
])
def test_bad_base_inertia(inertia, words):
    with pytest.raises(ParameterError) as ei:
        Arm.paper(base="free-floating", base_mass=50.0, base_inertia=inertia)
    msg = _err(ei, ValueError)
    assert "base_inertia" in msg and words in msg


@pytest.mark.parametrize("mass", [0.0, -5.0, np.inf, "x"])
def test_bad_base_mass(mass):
    with pytest.raises(ParameterError) as ei:
        Arm.paper(base="free-floating", base_mass=mass, base_inertia=[1.0, 1.0, 1.0])
    msg = _err(ei, ValueError)
    assert "base_mass" in msg and "kg" in msg


def test_root_link_without_inertia_and_no_base_mass():
    with pytest.raises(ModelError) as ei:
        Arm.paper(base="free-floating")
    msg = _err(ei, ValueError)
    assert "'base_link'" in msg and "base_mass" in msg and "base_inertia" in msg


def test_root_link_with_mass_but_no_rotational_inertia(tmp_path):
    path = tmp_path / "point_base.urdf"
    path.write_text(dsmc_pin.PAPER_URDF.read_text().replace(
        '<link name="base_link">', '<link name="base_link"><inertial><mass value="50"/>'
        '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>', 1))
    with pytest.raises(ParameterError) as ei:
        Arm.from_urdf(path, base="free-floating")
    msg = _err(ei, ValueError)
    assert "base_inertia" in msg and "'base_link'" in msg and "positive definite" in msg


def test_bad_base_kind_and_base_keys_on_a_fixed_arm():
    with pytest.raises(UnknownNameError) as ei:
        Arm.paper(base="floating")
    msg = _err(ei, KeyError)
    assert "'floating'" in msg and "'free-floating'" in msg and "'fixed'" in msg
    with pytest.raises(ParameterError) as ei:
        Arm.from_urdf(dsmc_pin.PAPER_URDF, base_mass=10.0)
    assert "base_mass" in _err(ei, ValueError)
    with pytest.raises(ParameterError) as ei:
        Arm.from_source({"kind": "paper", "base": "fixed", "base_com": [0, 0, 0]})
    assert "base_com" in _err(ei, ValueError)


@pytest.mark.parametrize("pose, words", [
    ([0, 0, 0, 0, 0, 0, 2.0], "unit quaternion"),
    ([0, 0, 0, 0.7071, 0, 0, 0.7071], "unit quaternion"),
    ([0, 0, 0, 0, 0, 0, 0.0], "norm 0.0"),
    (np.diag([1.0, 1.0, 2.0, 1.0]), "rigid transform"),
])
def test_bad_initial_base_pose(space_arm, pose, words):
    with pytest.raises(ParameterError) as ei:
        space_arm.full_state([0.0, 0.0], [0.0, 0.0], pose, key="initial.base_pose")
    msg = _err(ei, ValueError)
    assert "initial.base_pose" in msg and words in msg


def test_bad_full_configuration(space_arm):
    good = np.r_[0, 0, 0, 0, 0, 0, 1.0 + 5e-10, 0.1, 0.2]
    np.testing.assert_allclose(np.linalg.norm(space_arm.check_configuration(good)[3:7]), 1.0, rtol=0, atol=1e-15)
    with pytest.raises(ParameterError) as ei:
        space_arm.check_configuration(np.r_[0, 0, 0, 0.1, 0, 0, 1.0, 0.1, 0.2], key="q0")
    assert "q0" in _err(ei, ValueError) and "unit quaternion" in str(ei.value)
    with pytest.raises(DimensionError) as ei:
        space_arm.check_configuration([0.0, 0.1, 0.2], key="q0")
    assert "q0" in _err(ei, ValueError) and "(9,)" in str(ei.value)
    with pytest.raises(DimensionError) as ei:
        space_arm.full_state([0.0, 0.0, 0.0], [0.0, 0.0])
    assert "q_m0" in _err(ei, ValueError)


def test_what_a_floating_arm_does_not_offer(space_arm):
    for call in (lambda: space_arm.coriolis_matrix([0, 0], [0, 0]),
                 lambda: space_arm.forward_dynamics_derivatives([0, 0], [0, 0], [0, 0])):
        with pytest.raises(ModelError) as ei:
            call()
        assert "floating-base" in _err(ei, ValueError)


@pytest.mark.parametrize("method, nargs", [("mass_matrix", 1), ("inverse_mass_matrix", 1), ("gravity_torque", 1),
                                           ("g", 1), ("end_effector_position", 1), ("bias", 2), ("f", 2),
                                           ("inverse_dynamics", 3), ("forward_dynamics", 3)])
def test_joint_space_arguments_are_checked(space_arm, method, nargs):
    names = {1: ("q",), 2: ("q", "v"), 3: ("q", "v", "a" if method == "inverse_dynamics" else "tau")}[nargs]
    for i, name in enumerate(names):
        for bad, words in (([0.1, 0.2, 0.3], "shape (2,)"), ([0.1, np.nan], "finite")):
            args = [np.array([0.1, -0.2]) for _ in names]
            args[i] = bad
            with pytest.raises(DimensionError) as ei:
                getattr(space_arm, method)(*args)
            msg = _err(ei, ValueError)
            assert msg.startswith(f"{name} must") and words in msg, msg


def test_rk4_step_batch_is_the_chart_rk4(arm3d):
    """The package's manifold RK4 step equals this file's independent one, batched."""
    rng = np.random.default_rng(9)
    B = 3
    states = [arm3d.full_state(rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3), random_pose(rng)) for _ in range(B)]
    Q = np.stack([s[0] for s in states])
    V = np.stack([s[1] for s in states])
    T = rng.uniform(-1, 1, (B, 3))
    Q1, V1 = arm3d.rk4_step_batch(Q, V, T, 1e-2)
    for i in range(B):
        Qr, Vr = rk4_chart(arm3d, Q[i], V[i], T[i], 1e-2)
        np.testing.assert_allclose(Q1[i], Qr, rtol=0, atol=1e-13)
        np.testing.assert_allclose(V1[i], Vr, rtol=0, atol=1e-12)
    # the chart rate: moving U along U̇ moves the configuration with velocity Vf
    U = rng.normal(size=(B, arm3d.nv)) * 0.5
    Ud = arm3d.tangent_rate_batch(Q, U, V)
    h = 1e-7
    for i in range(B):
        a = pin.integrate(arm3d.model, Q[i], U[i] - h * Ud[i])
        b = pin.integrate(arm3d.model, Q[i], U[i] + h * Ud[i])
        mid = pin.integrate(arm3d.model, Q[i], U[i])
        vel = (pin.difference(arm3d.model, mid, b) - pin.difference(arm3d.model, mid, a)) / (2 * h)
        np.testing.assert_allclose(vel, V[i], rtol=0, atol=1e-6)


def test_end_effector_in_base_and_world_frames(space_arm):
    """The paper arm's tool at q = 0 lies 2 m along the base's +x; the world position follows
    the base pose (a quarter turn about z sends it to +y, plus the base's translation)."""
    np.testing.assert_allclose(space_arm.end_effector_position([0.0, 0.0]), [2.0, 0.0, 0.0], rtol=0, atol=1e-12)
    pose = np.r_[0.5, -1.0, 2.0, 0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]
    Qf, _ = space_arm.full_state([0.0, 0.0], [0.0, 0.0], pose)
    np.testing.assert_allclose(space_arm.end_effector_position_full(Qf), [0.5, 1.0, 2.0], rtol=0, atol=1e-12)
    assert space_arm.end_effector_position_full(np.stack([Qf, Qf])).shape == (2, 3)


def test_rk4_step_with_stage_inputs_and_the_plant_flag(space_arm):
    """(u1, u2, u4) stage torques equal a held torque when all three are the same, and
    differ when they differ; the plant stage tells the arms apart by ``floating``."""
    assert space_arm.floating is True and Arm.paper().floating is False
    Q, V = space_arm.full_state([0.2, -0.3], [0.5, 0.1])
    Q, V = Q[None], V[None]
    u = np.array([[2.0, -1.0]])
    held = space_arm.rk4_step_batch(Q, V, u, 1e-2)
    staged = space_arm.rk4_step_batch(Q, V, (u, u, u), 1e-2)
    np.testing.assert_array_equal(held[0], staged[0])
    np.testing.assert_array_equal(held[1], staged[1])
    ramp = space_arm.rk4_step_batch(Q, V, (u, 2 * u, 3 * u), 1e-2)
    assert np.abs(ramp[1] - held[1]).max() > 1e-3
