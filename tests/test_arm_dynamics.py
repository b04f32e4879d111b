"""The paper's two-link arm: Pinocchio's dynamics against independent references.

References used here, none of them the package's own output:

* the paper's closed forms for M, C and G (Section 4; Liu Jinkun's two-link arm),
  written out below from the printed equations, with p = [2.90, 0.76, 0.87, 3.04, 0.87]
  and g = 9.8 m/s²;
* the parameters p1..p5 recomputed from the masses and lengths in the URDF file,
  read with the standard-library XML parser;
* finite differences (five-point central stencil, truncation O(h⁴)) for Ṁ and for the
  forward-dynamics derivatives;
* algebraic laws: Ṁ − 2C skew-symmetric, ABA ∘ RNEA = identity, M⁻¹ M = I;
* a second route to the same model (a rewritten URDF for scaled masses, a pickle
  round trip).
"""

import pickle
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest
from helpers import fd_jacobian

import dsmc_pin
from dsmc_pin import Arm, ArmSource, JointFriction
from dsmc_pin.arm import PAPER_GRAVITY
from dsmc_pin.urdf import write_scaled_urdf

G_PAPER = 9.8
N_STATES = 50
TOL = 1e-10

# A friction model with both terms active.  The tanh velocity scale is 0.5 rad/s so
# that finite differences with h = 1e-3 resolve its curvature (with the default
# 1e-2 rad/s the tanh is a near step and no fixed-step stencil is accurate).
FRICTION = JointFriction(viscous=np.array([0.3, 0.2]), coulomb=np.array([0.5, 0.4]),
                         coulomb_velocity=0.5)


# ---------------------------------------------------------------- closed forms (paper)
def M_paper(q):
    c2 = np.cos(q[1])
    return np.array([[3.66 + 1.74 * c2, 0.76 + 0.87 * c2],
                     [0.76 + 0.87 * c2, 0.76]])


def C_paper(q, v):
    s2 = np.sin(q[1])
    return np.array([[-0.87 * v[1] * s2, -0.87 * (v[0] + v[1]) * s2],
                     [0.87 * v[0] * s2, 0.0]])


def G_paper(q, g=G_PAPER):
    c12 = np.cos(q[0] + q[1])
    return np.array([3.04 * g * np.cos(q[0]) + 0.87 * g * c12, 0.87 * g * c12])


def F_formula(fr, v):
    """F(q̇) = b q̇ + c tanh(q̇ / v_c), written out independently of JointFriction.torque."""
    return fr.viscous * v + fr.coulomb * np.tanh(v / fr.coulomb_velocity)


def states(seed, n=2, count=N_STATES):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield (rng.uniform(-np.pi, np.pi, n), rng.uniform(-3.0, 3.0, n),
               rng.uniform(-5.0, 5.0, n), rng.uniform(-40.0, 40.0, n))


@pytest.fixture(scope="module")
def friction_arm(paper_arm):
    return paper_arm.with_friction(FRICTION)


@pytest.fixture(params=["no-friction", "friction"])
def arm(request, paper_arm, friction_arm):
    return paper_arm if request.param == "no-friction" else friction_arm


# ---------------------------------------------------------------- the bundled file
def test_bundled_urdf_is_a_file(paper_arm):
    assert dsmc_pin.PAPER_URDF.exists()
    assert dsmc_pin.PAPER_URDF.is_file()
    assert paper_arm.urdf_path == dsmc_pin.PAPER_URDF.resolve()


def _floats(text):
    return np.array([float(x) for x in text.split()])


def test_urdf_parameters_give_paper_p1_to_p5():
    """p1..p5 recomputed from the URDF's masses, COMs, inertias and link length."""
    root = ET.parse(dsmc_pin.PAPER_URDF).getroot()
    links = {link.get("name"): link for link in root.findall("link")}
    joints = {j.get("name"): j for j in root.findall("joint")}

    def inertial(name):
        el = links[name].find("inertial")
        com = _floats(el.find("origin").get("xyz"))
        rpy = _floats(el.find("origin").get("rpy"))
        mass = float(el.find("mass").get("value"))
        I = {k: float(v) for k, v in el.find("inertia").attrib.items()}
        return com, rpy, mass, I

    for jname in ("joint1", "joint2"):
        j = joints[jname]
        assert j.get("type") == "revolute"
        np.testing.assert_array_equal(_floats(j.find("axis").get("xyz")), [0, -1, 0])
    l1_vec = _floats(joints["joint2"].find("origin").get("xyz"))
    np.testing.assert_array_equal(l1_vec[1:], [0, 0])  # link 1 lies along x
    l1 = l1_vec[0]

    (c1, rpy1, m1, I1), (c2, rpy2, m2, I2) = inertial("link1"), inertial("link2")
    for com, rpy, I in ((c1, rpy1, I1), (c2, rpy2, I2)):
        np.testing.assert_array_equal(com[1:], [0, 0])  # COM on the link axis (planar arm)
        np.testing.assert_array_equal(rpy, [0, 0, 0])
        assert I["ixy"] == I["ixz"] == I["iyz"] == 0.0
        assert I["iyy"] == I["izz"] and 0 < I["ixx"] < I["iyy"]
        # Triangle inequalities of a rigid body's principal moments.
        a, b, c = sorted((I["ixx"], I["iyy"], I["izz"]))
        assert a + b >= c

    lc1, lc2 = c1[0], c2[0]
    Iy1, Iy2 = I1["iyy"], I2["iyy"]  # moment about the joint (y) axis, at the COM
    p = np.array([
        Iy1 + m1 * lc1**2 + m2 * l1**2,
        Iy2 + m2 * lc2**2,
        m2 * l1 * lc2,
        m1 * lc1 + m2 * l1,
        m2 * lc2,
    ])
    np.testing.assert_allclose(p, [2.90, 0.76, 0.87, 3.04, 0.87], rtol=0, atol=1e-12)


# ---------------------------------------------------------------- closed forms
def test_mass_matrix_matches_paper(paper_arm):
    for q, _, _, _ in states(1):
        np.testing.assert_allclose(paper_arm.mass_matrix(q), M_paper(q), rtol=0, atol=TOL)


def test_coriolis_matrix_and_product_match_paper(paper_arm):
    for q, v, _, _ in states(2):
        np.testing.assert_allclose(paper_arm.coriolis_matrix(q, v), C_paper(q, v), rtol=0, atol=TOL)
        # C q̇ from RNEA's bias term, independently of computeCoriolisMatrix.
        Cv = paper_arm.bias(q, v) - paper_arm.gravity_torque(q)
        np.testing.assert_allclose(Cv, C_paper(q, v) @ v, rtol=0, atol=TOL)


def test_gravity_and_bias_match_paper(paper_arm):
    for q, v, _, _ in states(3):
        np.testing.assert_allclose(paper_arm.gravity_torque(q), G_paper(q), rtol=0, atol=TOL)
        np.testing.assert_allclose(paper_arm.bias(q, v), C_paper(q, v) @ v + G_paper(q), rtol=0, atol=TOL)


def test_default_gravity_is_the_papers_9_8(paper_arm):
    np.testing.assert_array_equal(paper_arm.gravity, [0.0, 0.0, -9.8])
    np.testing.assert_array_equal(PAPER_GRAVITY, [0.0, 0.0, -9.8])
    # At q = 0 the arm is horizontal: G = [(p4 + p5) g, p5 g] with g = 9.8, not 9.81.
    np.testing.assert_allclose(paper_arm.gravity_torque([0.0, 0.0]), [3.91 * 9.8, 0.87 * 9.8],
                               rtol=0, atol=TOL)
    # A plain URDF load keeps Pinocchio's default 9.81 (documented in Arm.from_urdf).
    plain = Arm.from_urdf(dsmc_pin.PAPER_URDF)
    np.testing.assert_allclose(plain.gravity_torque([0.0, 0.0]), [3.91 * 9.81, 0.87 * 9.81],
                               rtol=0, atol=TOL)


def test_zero_gravity_orbit():
    orbit = Arm.paper(gravity=[0.0, 0.0, 0.0])
    np.testing.assert_array_equal(orbit.gravity, [0.0, 0.0, 0.0])
    for q, v, _, _ in states(4):
        np.testing.assert_allclose(orbit.gravity_torque(q), [0.0, 0.0], rtol=0, atol=TOL)
        np.testing.assert_allclose(orbit.bias(q, v), C_paper(q, v) @ v, rtol=0, atol=TOL)


def test_frames_q0_horizontal_and_q1_lifts(paper_arm):
    """Joint axes -y in the x-z plane: tool at (cos q1 + cos(q1+q2), 0, sin q1 + sin(q1+q2))."""
    for q, _, _, _ in states(5, count=10):
        expected = [np.cos(q[0]) + np.cos(q[0] + q[1]), 0.0, np.sin(q[0]) + np.sin(q[0] + q[1])]
        np.testing.assert_allclose(paper_arm.end_effector_position(q), expected, rtol=0, atol=TOL)
    assert paper_arm.end_effector_position([0.1, 0.0])[2] > 0  # +q1 lifts against gravity -z


# ---------------------------------------------------------------- algebraic laws
@pytest.mark.parametrize("which", ["paper", "ur5"])
@pytest.mark.slow
def test_mdot_minus_2c_is_skew_symmetric(which, paper_arm, ur5_arm):
    a = paper_arm if which == "paper" else ur5_arm
    rng = np.random.default_rng(6)
    for _ in range(10):
        q = rng.uniform(-np.pi, np.pi, a.n)
        v = rng.uniform(-3.0, 3.0, a.n)
        # Ṁ = d/dt M(q(t)) = derivative of M along the direction q̇.
        Mdot = fd_jacobian(lambda t, q=q, v=v: a.mass_matrix(q + t[0] * v).ravel(), np.zeros(1), h=2e-4)[:, 0]
        N = Mdot.reshape(a.n, a.n) - 2 * a.coriolis_matrix(q, v)
        np.testing.assert_allclose(N + N.T, np.zeros((a.n, a.n)), rtol=0, atol=TOL)
        assert np.abs(N).max() > 1e-3  # N itself is not trivially zero


def test_aba_inverts_rnea(arm):
    for q, v, a, _ in states(7):
        tau = arm.inverse_dynamics(q, v, a)
        np.testing.assert_allclose(arm.forward_dynamics(q, v, tau), a, rtol=0, atol=TOL)


def test_inverse_mass_matrix(paper_arm):
    for q, _, _, _ in states(8):
        M, Mi = paper_arm.mass_matrix(q), paper_arm.inverse_mass_matrix(q)
        np.testing.assert_allclose(Mi @ M, np.eye(2), rtol=0, atol=TOL)
        np.testing.assert_allclose(M @ Mi, np.eye(2), rtol=0, atol=TOL)


def test_forward_dynamics_derivatives_match_finite_differences(arm):
    for q, v, _, tau in states(9, count=15):
        dq, dv, dtau = arm.forward_dynamics_derivatives(q, v, tau)
        Jq = fd_jacobian(lambda x, v=v, tau=tau: arm.forward_dynamics(x, v, tau), q)
        Jv = fd_jacobian(lambda x, q=q, tau=tau: arm.forward_dynamics(q, x, tau), v)
        Jt = fd_jacobian(lambda x, q=q, v=v: arm.forward_dynamics(q, v, x), tau)
        np.testing.assert_allclose(dq, Jq, rtol=0, atol=TOL)
        np.testing.assert_allclose(dv, Jv, rtol=0, atol=TOL)
        np.testing.assert_allclose(dtau, Jt, rtol=0, atol=TOL)
        np.testing.assert_allclose(dtau, np.linalg.inv(M_paper(q)), rtol=0, atol=TOL)


def test_f_and_g_reproduce_eq3(arm):
    """q̈ = f(x) + g(x) τ with f = −M⁻¹(C q̇ + G + F), g = M⁻¹ (eq. 3), from the closed forms."""
    fr = arm.friction
    for q, v, _, tau in states(10):
        Mi = np.linalg.inv(M_paper(q))
        f_ref = -Mi @ (C_paper(q, v) @ v + G_paper(q) + F_formula(fr, v))
        np.testing.assert_allclose(arm.f(q, v), f_ref, rtol=0, atol=TOL)
        np.testing.assert_allclose(arm.g(q), Mi, rtol=0, atol=TOL)
        np.testing.assert_allclose(arm.forward_dynamics(q, v, tau), f_ref + Mi @ tau, rtol=0, atol=TOL)


def test_friction_is_added_to_the_torque_explicitly(paper_arm, friction_arm):
    for q, v, a, tau in states(11):
        F = F_formula(FRICTION, v)
        assert np.abs(F).min() > 1e-3  # friction really acts in this state
        np.testing.assert_allclose(friction_arm.friction_torque(v), F, rtol=0, atol=TOL)
        acc = pin.aba(paper_arm.model, paper_arm.model.createData(), q, v, tau - F)
        np.testing.assert_allclose(friction_arm.forward_dynamics(q, v, tau), acc, rtol=0, atol=TOL)
        np.testing.assert_allclose(friction_arm.forward_dynamics(q, v, tau),
                                   paper_arm.forward_dynamics(q, v, tau - F), rtol=0, atol=TOL)
        np.testing.assert_allclose(friction_arm.inverse_dynamics(q, v, a),
                                   paper_arm.inverse_dynamics(q, v, a) + F, rtol=0, atol=TOL)
        np.testing.assert_allclose(paper_arm.friction_torque(v), [0.0, 0.0], rtol=0, atol=0)


# ---------------------------------------------------------------- batched methods
@pytest.mark.parametrize("batch", [1, 3, 64])
def test_batch_methods_match_single_state(arm, batch, monkeypatch):
    calls = []
    for fname in ("rneaInParallel", "abaInParallel"):
        original = getattr(pin, fname)

        def spy(*args, _orig=original, _name=fname):
            calls.append(_name)
            return _orig(*args)

        monkeypatch.setattr(pin, fname, spy)
    rng = np.random.default_rng(12)
    Q = rng.uniform(-np.pi, np.pi, (batch, 2))
    V = rng.uniform(-3.0, 3.0, (batch, 2))
    A = rng.uniform(-5.0, 5.0, (batch, 2))
    T = rng.uniform(-40.0, 40.0, (batch, 2))
    for threads in (None, 1, 2):
        tau_b = arm.rnea_batch(Q, V, A, threads=threads)
        acc_b = arm.aba_batch(Q, V, T, threads=threads)
        assert tau_b.shape == acc_b.shape == (batch, 2)
        for i in range(batch):
            np.testing.assert_allclose(tau_b[i], arm.inverse_dynamics(Q[i], V[i], A[i]), rtol=0, atol=TOL)
            np.testing.assert_allclose(acc_b[i], arm.forward_dynamics(Q[i], V[i], T[i]), rtol=0, atol=TOL)
    # Large batches go through Pinocchio's OpenMP routines, small ones through a loop.
    if batch == 64:
        assert calls.count("rneaInParallel") == 3 and calls.count("abaInParallel") == 3
    else:
        assert calls == []


# ---------------------------------------------------------------- other routes to the model
def test_scaled_masses_two_routes_and_closed_form(paper_arm, tmp_path):
    s1, s2 = 1.3, 0.7
    scaled = paper_arm.with_scaled_masses([s1, s2])
    path = write_scaled_urdf(dsmc_pin.PAPER_URDF, tmp_path / "scaled.urdf", {"link1": s1, "link2": s2})
    from_file = Arm.from_urdf(path, gravity=PAPER_GRAVITY)
    # Closed form: scaling link i's mass and inertia by s_i scales its part of each p_k.
    I1, m1, lc1, m2, lc2, l1, I2 = 0.51, 2.6, 0.5, 1.74, 0.5, 1.0, 0.325
    p1 = s1 * (I1 + m1 * lc1**2) + s2 * m2 * l1**2
    p2, p3 = s2 * (I2 + m2 * lc2**2), s2 * m2 * l1 * lc2
    p4, p5 = s1 * m1 * lc1 + s2 * m2 * l1, s2 * m2 * lc2
    for q, v, _, _ in states(13):
        c2, s2q = np.cos(q[1]), np.sin(q[1])
        M_ref = np.array([[p1 + p2 + 2 * p3 * c2, p2 + p3 * c2], [p2 + p3 * c2, p2]])
        C_ref = np.array([[-p3 * v[1] * s2q, -p3 * (v[0] + v[1]) * s2q], [p3 * v[0] * s2q, 0.0]])
        G_ref = np.array([p4 * G_PAPER * np.cos(q[0]) + p5 * G_PAPER * np.cos(q[0] + q[1]),
                          p5 * G_PAPER * np.cos(q[0] + q[1])])
        for a in (scaled, from_file):
            np.testing.assert_allclose(a.mass_matrix(q), M_ref, rtol=0, atol=TOL)
            np.testing.assert_allclose(a.bias(q, v), C_ref @ v + G_ref, rtol=0, atol=TOL)
        np.testing.assert_allclose(scaled.mass_matrix(q), from_file.mass_matrix(q), rtol=0, atol=TOL)
        np.testing.assert_allclose(scaled.bias(q, v), from_file.bias(q, v), rtol=0, atol=TOL)


def test_scalar_mass_scale_two_routes(paper_arm, tmp_path):
    scaled = paper_arm.with_scaled_masses(1.25)
    from_file = Arm.from_urdf(write_scaled_urdf(dsmc_pin.PAPER_URDF, tmp_path / "s.urdf", 1.25),
                              gravity=PAPER_GRAVITY)
    assert scaled.source.mass_scale == (1.25, 1.25)
    for q, v, _, _ in states(14):
        np.testing.assert_allclose(scaled.mass_matrix(q), 1.25 * M_paper(q), rtol=0, atol=TOL)
        np.testing.assert_allclose(scaled.mass_matrix(q), from_file.mass_matrix(q), rtol=0, atol=TOL)
        np.testing.assert_allclose(scaled.bias(q, v), from_file.bias(q, v), rtol=0, atol=TOL)
    # The original arm is untouched.
    np.testing.assert_allclose(paper_arm.mass_matrix([0.2, 0.3]), M_paper([0.2, 0.3]), rtol=0, atol=TOL)


def _variants(paper_arm):
    return {
        "paper": paper_arm,
        "friction": paper_arm.with_friction(FRICTION),
        "scaled": paper_arm.with_scaled_masses([1.3, 0.7]).with_scaled_masses(2.0),
        "orbit": Arm.paper(gravity=[0.0, 0.0, 0.0]),
        "urdf-ee": Arm.from_urdf(dsmc_pin.PAPER_URDF, ee_frame="link1", gravity=[0.0, 1.0, -9.0]),
    }


@pytest.mark.parametrize("variant", ["paper", "friction", "scaled", "orbit", "urdf-ee"])
def test_pickle_rebuilds_an_identical_arm(paper_arm, variant):
    a = _variants(paper_arm)[variant]
    b = pickle.loads(pickle.dumps(a))
    c = Arm.from_source(ArmSource.from_dict(a.source.to_dict()))
    for other in (b, c):
        assert other is not a
        assert other.source == a.source
        assert other.n == a.n and other.joint_names == a.joint_names
        assert other.ee_frame == a.ee_frame
        np.testing.assert_array_equal(other.gravity, a.gravity)
        np.testing.assert_array_equal(other.friction.viscous, a.friction.viscous)
        np.testing.assert_array_equal(other.friction.coulomb, a.friction.coulomb)
        for q, v, _, tau in states(15, count=10):
            np.testing.assert_allclose(other.mass_matrix(q), a.mass_matrix(q), rtol=0, atol=1e-12)
            np.testing.assert_allclose(other.bias(q, v), a.bias(q, v), rtol=0, atol=1e-12)
            np.testing.assert_allclose(other.forward_dynamics(q, v, tau), a.forward_dynamics(q, v, tau),
                                       rtol=0, atol=1e-12)
            np.testing.assert_allclose(other.end_effector_position(q), a.end_effector_position(q),
                                       rtol=0, atol=1e-12)
    if variant == "scaled":
        assert b.source.mass_scale == (2.6, 1.4)
        np.testing.assert_allclose(b.mass_matrix([0.0, 0.0])[1, 1], 0.76 * 1.4, rtol=0, atol=TOL)


# ---------------------------------------------------------------- housekeeping (issues 11, 12)
def test_gravity_torque_of_a_batch(paper_arm):
    """(B, n) in, (B, n) out, each row the paper's closed form G(q)."""
    rng = np.random.default_rng(21)
    Q = rng.uniform(-np.pi, np.pi, (6, 2))
    G = paper_arm.gravity_torque(Q)
    assert G.shape == (6, 2)
    for q, g in zip(Q, G, strict=True):
        np.testing.assert_allclose(g, G_paper(q), rtol=0, atol=TOL)


def test_default_threads_one_rule(monkeypatch):
    """DSMC_PIN_THREADS wins; otherwise the caller's default; otherwise all cores."""
    import os

    from dsmc_pin.arm import default_threads

    monkeypatch.delenv("DSMC_PIN_THREADS", raising=False)
    assert default_threads() == max(1, os.cpu_count() or 1) == Arm.default_threads()
    assert default_threads(default=1) == 1
    monkeypatch.setenv("DSMC_PIN_THREADS", " 3 ")
    assert default_threads() == 3 and default_threads(default=1) == 3


def test_bundled_urdf_is_read_with_importlib_resources():
    from importlib.resources import files

    from dsmc_pin.urdf import paper_urdf_path

    assert paper_urdf_path() == dsmc_pin.PAPER_URDF
    assert str(files("dsmc_pin.urdf_data") / "two_link.urdf") == str(dsmc_pin.PAPER_URDF)


def test_locked_joint_without_a_value_is_locked_at_neutral():
    """A list (or a None value, as scenario files produce) locks at the neutral angle 0:
    the remaining 1-joint arm has M = M_paper([q1, 0])[0, 0] and G = G_paper([q1, 0])[0]."""
    import json

    src = ArmSource(kind="urdf", name=str(dsmc_pin.PAPER_URDF), locked_joints=(("joint2", None),),
                    gravity=tuple(PAPER_GRAVITY))
    arm = Arm.from_source(json.loads(json.dumps(src.to_dict())))
    assert arm.n == 1 and arm.joint_names == ["joint1"]
    assert arm.source.locked_joints == (("joint2", 0.0),)
    for q1 in (-0.7, 0.0, 1.3):
        np.testing.assert_allclose(arm.mass_matrix([q1]), [[M_paper([q1, 0.0])[0, 0]]], rtol=0, atol=TOL)
        np.testing.assert_allclose(arm.gravity_torque([q1]), [G_paper([q1, 0.0])[0]], rtol=0, atol=TOL)
    same = Arm.from_urdf(dsmc_pin.PAPER_URDF, locked_joints=["joint2"], gravity=PAPER_GRAVITY)
    assert same.source == arm.source
