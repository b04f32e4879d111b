"""The MuJoCo comparison loop of the benchmark (scripts/mujoco_loop.py, issue 14) runs the
same experiment as the engine: MuJoCo's model of the URDF is Pinocchio's, and its
closed loop reproduces the engine's ``ctc-pid`` run.

MuJoCo is a benchmark extra: the module is skipped without it.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from helpers import load_script

from dsmc_pin import Arm
from dsmc_pin.controllers.pid import PIDParams
from dsmc_pin.scenarios import builtin_scenario
from dsmc_pin.urdf import paper_urdf_path

mujoco = pytest.importorskip("mujoco")

DURATION, DT = 2.0, 1e-3
ONSETS = (0.5 * DURATION, 0.75 * DURATION)    # joint2 x 0.5, joint1 x 0.6 (short-run rule)
K_MIN = 0.5                                   # the weakest actuator after the faults
OMEGA, PHASE, DIST = math.pi, np.array([math.pi / 2, 0.0]), 0.5


loop = load_script("mujoco_loop")


@pytest.fixture(scope="module")
def arm():
    return Arm.paper()


def engine_run(disturbance: bool):
    """The engine's ctc-pid on the paper scenario, 2 s, faults at the short-run onsets."""
    changes = {"duration": DURATION, "dt": DT, "integrator": "rk4", "controller.name": "ctc-pid",
               "faults": [{"type": "loss", "joint": "joint2", "onset": ONSETS[0], "factor": 0.5},
                          {"type": "loss", "joint": "joint1", "onset": ONSETS[1], "factor": 0.6}]}
    if not disturbance:
        changes["disturbance"] = {"type": "none"}
    r = builtin_scenario("paper-fault", **changes).run()
    assert not r.diverged and r.q.shape == (round(DURATION / DT), 2)
    np.testing.assert_allclose(r.t, np.arange(r.q.shape[0]) * DT, rtol=0, atol=1e-12)
    return r


def l1_norm_error_response(kd: float, kp: float, ki: float) -> float:
    """∫|h| of the impulse response of s / (s³ + k_d s² + k_p s + k_i): the peak-to-peak
    gain from an acceleration disturbance W (rad/s²) to the error of computed torque
    with PID (pid.py's module doc: (s³ + K_d s² + K_p s + K_i) E = s W), so that
    |e|_∞ <= ∫|h| · |W|_∞ for any W.  Computed from the companion form, h = c e^{At} b."""
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-ki, -kp, -kd]])
    w, V = np.linalg.eig(A)
    t = np.linspace(0.0, 6.0, 600_001)          # slowest pole: e^{-6 * 4} ~ 4e-11 left
    h = np.real((V[1][None, :] * np.exp(np.outer(t, w))) @ np.linalg.solve(V, [0.0, 0.0, 1.0]))
    return float(np.sum(0.5 * (np.abs(h[1:]) + np.abs(h[:-1])) * np.diff(t)))     # trapezoid rule


def test_model_matches_pinocchio(arm):
    """MuJoCo's mass matrix (mj_fullM) and bias forces (qfrc_bias = C(q, q̇)q̇ + G(q))
    equal Pinocchio's M(q) (CRBA) and RNEA(q, q̇, 0) at random states, to 1e-9: the
    same inertias, joint axes and gravity (9.8 m/s²), nothing added by the import."""
    _, m = loop.mujoco_model(paper_urdf_path())
    d = mujoco.MjData(m)
    assert m.nq == m.nv == arm.n == 2
    assert tuple(m.opt.gravity) == (0.0, 0.0, -9.8) and m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
    rng = np.random.default_rng(14)
    M = np.zeros((2, 2))
    for _ in range(50):
        q, v = rng.uniform(-math.pi, math.pi, 2), rng.uniform(-8.0, 8.0, 2)
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_forward(m, d)
        if hasattr(d, "qM"):
            mujoco.mj_fullM(m, M, d.qM)
        else:
            mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(M, arm.mass_matrix(q), rtol=0, atol=1e-9)
        np.testing.assert_allclose(d.qfrc_bias, pin.rnea(arm.model, arm.data, q, v, np.zeros(2)),
                                   rtol=0, atol=1e-9)
        # and the acceleration of a torque: MuJoCo's forward dynamics against ABA
        tau = rng.uniform(-50.0, 50.0, 2)
        d.qfrc_applied[:] = tau
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(d.qacc, pin.aba(arm.model, arm.data, q, v, tau), rtol=0, atol=1e-9)


def test_same_closed_loop_as_the_engine_without_disturbance():
    """With u_d = 0 every input is constant over a step in both loops (u at t_k, the
    fault factors at t_k), both integrate with the classic RK4 tableau at 1 ms and both
    evaluate the same law: the runs differ by floating-point round-off only (two
    dynamics implementations, each exact to ~1e-15 relative; the loop is stable and
    does not accumulate it).  Measured: 7e-16 rad, 4e-13 N·m.  Faults included."""
    r = engine_run(disturbance=False)
    log_q, log_u = loop.mujoco_ctc_pid_loop(paper_urdf_path(), DURATION, DT, disturbance=0.0)
    np.testing.assert_allclose(log_q, r.q, rtol=0, atol=1e-10)
    np.testing.assert_allclose(log_u, r.tau_cmd, rtol=0, atol=1e-8)


def test_tracks_the_closed_form_error_decay():
    """Before the first fault, without disturbance, the error follows the closed form of
    the bumpless start (pid.py): e(t) = (e0 + (ė0 + 8 e0) t) e^{−8t} with e(0) = (−0.5, 0)
    rad and ė(0) = (0, −π) rad/s.  The MuJoCo loop holds the torque over each 1 ms step,
    which to first order acts as the continuous law evaluated dt/2 late: a time shift of
    the solution, |δe| <= (dt/2)·max|ė| = (dt/2)·π (ė of the closed form peaks at −π,
    joint2, t = 0).  Measured: 3.6e-4 rad (1.6e-3 allowed)."""
    log_q, _ = loop.mujoco_ctc_pid_loop(paper_urdf_path(), DURATION, DT, disturbance=0.0)
    t = np.arange(log_q.shape[0]) * DT
    e = log_q - np.sin(OMEGA * t[:, None] + PHASE)
    e0, ed0 = np.array([-0.5, 0.0]), np.array([0.0, -math.pi])
    closed = (e0 + (ed0 + 8.0 * e0) * t[:, None]) * np.exp(-8.0 * t[:, None])
    pre = t < ONSETS[0]
    assert np.abs(e[pre] - closed[pre]).max() <= 0.5 * DT * math.pi
    assert np.abs(e[(t >= 0.8) & pre]).max() < 0.01          # converged: 0.5 rad down to < 0.01
    assert np.all(np.isfinite(log_q))


def test_paper_run_agrees_with_the_engine(arm):
    """The paper scenario (disturbance on) against the engine's ctc-pid.  The one
    difference: MuJoCo's RK4 holds qfrc_applied over the step, so the plant sees
    u_d(t_k) for t in [t_k, t_k + dt), while the engine evaluates u_d at the RK4 stage
    times (the continuous disturbance).  Per joint |u_d(t) − u_d(t_k)| <= A ω dt
    (A = 0.5 N·m, ω = π rad/s); it enters the error dynamics as W = M⁻¹ δ, and the
    error of computed torque responds to W at most by ∫|h| |W|_∞ (peak-to-peak gain of
    s / (s³ + K(K_d s² + K_p s + K_i))).  The faults scale the feedback by K; the
    bound uses the weakest actuator, K = 0.5 (treating M⁻¹KM as K), and the largest
    ||M⁻¹|| over all configurations:  tol = ∫|h| · max||M⁻¹|| · √n · A ω dt
    (≈ 5.9e-5 rad; measured 7.4e-6 rad)."""
    p = PIDParams()
    kd, kp, ki = (float(np.atleast_1d(x)[0]) for x in (p.kd, p.kp, p.ki))
    gain = l1_norm_error_response(K_MIN * kd, K_MIN * kp, K_MIN * ki)
    # M depends on q2 only (the paper's closed form): its smallest eigenvalue over a grid
    minv = max(np.linalg.norm(np.linalg.inv(arm.mass_matrix([0.0, q2])), 2)
               for q2 in np.linspace(-math.pi, math.pi, 721))
    tol = gain * minv * math.sqrt(2) * DIST * OMEGA * DT
    r = engine_run(disturbance=True)
    log_q, log_u = loop.mujoco_ctc_pid_loop(paper_urdf_path(), DURATION, DT)
    dq = np.abs(log_q - r.q).max()
    assert dq <= tol, (dq, tol)
    # and the difference is there (the runs are not the same computation): the hold
    # changes the trajectory by more than round-off
    assert dq > 1e-9
