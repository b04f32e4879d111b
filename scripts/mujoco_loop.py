#!/usr/bin/env python
"""The paper experiment written as a MuJoCo user writes it: the comparison loop of issue 14.

MuJoCo loads the same URDF as dsmc-pin (``urdf/two_link.urdf``), integrates with its
RK4 at dt = 1 ms (one ``mj_step`` per control period) and a computed-torque PID in
numpy on 1-D arrays closes the loop, with the inertia matrix from ``mj_fullM`` and the
bias forces C(q, q̇)q̇ + G(q) from ``qfrc_bias``:

    e = q − q_d,   ξ = ∫ e dt,
    u = M(q) (q̈_d − K_d ė − K_p e − K_i ξ) + C(q, q̇) q̇ + G(q)            (N·m)

with the gains of the engine's ``ctc-pid`` (K_d = 46 s⁻¹, K_p = 544 s⁻², K_i = 1920 s⁻³:
poles (−8, −8, −30) rad/s) and its bumpless start (dsmc_pin/controllers/pid.py): ξ(0)
is chosen so that the fast pole's part z = −(K_d − b) ė − (K_p − c) e − K_i ξ is 0 at
t = 0 (s² + b s + c = (s + 8)² the slow factor, computed here from the gains by
:func:`slow_factor`, pid.py's rule), once, before the first step.  The
engine's ``ctc-pid`` also bounds |z| <= i_max = 200 rad/s² (anti-windup); on this
scenario |z| stays below 76 rad/s² for the whole 40 s (measured), so the plain law is
the same law here and the loop leaves the clamp out, as a user would.  The two runs can
then be compared number for number (tests/test_mujoco_loop.py).

The scenario is the paper's (builtin ``paper-fault``): q_d = sin(πt + φ), φ = (π/2, 0)
rad; disturbance u_d = 0.5 sin(πt + φ) N·m per joint; loss of effectiveness K on the
applied torque, joint2 × 0.5 from 25 s and joint1 × 0.6 from 30 s (for a run shorter
than 30 s: from 0.5·duration and 0.75·duration); q(0) = (0.5, 0) rad, q̇(0) = 0.  The
plant receives K·u + u_d through ``qfrc_applied``, held over the step (MuJoCo's RK4 holds
the applied forces; the engine evaluates u_d at the RK4 stage times: the only
difference between the two runs).

mujoco is a benchmark and test extra, not a dependency of dsmc-pin: it is imported
inside the functions.  The script imports nothing of dsmc-pin (neither the package nor
numba): it is the yardstick of the whole-process comparison of issue 21 (benchmark (b)),
so it pays for the standard library, numpy and mujoco only, as a MuJoCo user's script
would.  The gains are the defaults of ``dsmc_pin.controllers.pid.PIDParams`` and the URDF
is the bundled one (``dsmc_pin.urdf.paper_urdf_path()``), copied here as constants and a
path: tests/test_mujoco_loop_plain.py checks that they agree and that no dsmc_pin or numba
module is imported.

    python scripts/mujoco_loop.py            # one 40 s run: wall time and final error
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

__all__ = ["mujoco_ctc_pid_loop", "mujoco_model"]

#: The paper's gravity (Section 4), m/s², the vector of ``dsmc_pin.Arm.paper()``.
PAPER_GRAVITY = (0.0, 0.0, -9.8)

#: The bundled paper URDF: the repository's ``urdf/``, installed as the data package
#: ``dsmc_pin.urdf_data`` (the file ``dsmc_pin.urdf.paper_urdf_path()`` returns).
PAPER_URDF = ROOT / "urdf" / "two_link.urdf"

#: The engine's ctc-pid gains, the defaults of ``dsmc_pin.controllers.pid.PIDParams``:
#: K_p (1/s²), K_d (1/s), K_i (1/s³).
KP, KD, KI = 544.0, 46.0, 1920.0


def slow_factor(kp: float, kd: float, ki: float) -> tuple[float, float]:
    """(b, c) with s³ + kd s² + kp s + ki = (s − p_f)(s² + b s + c), p_f the real root of
    largest magnitude (``dsmc_pin.controllers.pid.slow_factor``'s rule, for scalars);
    ki = 0 gives (kd, kp)."""
    if ki == 0:
        return float(kd), float(kp)
    roots = np.roots([1.0, float(kd), float(kp), float(ki)])
    real = roots[np.abs(roots.imag) <= 1e-9 * np.abs(roots).max()].real
    pf = real[np.argmax(np.abs(real))]
    return float(kd + pf), float(-ki / pf)


def mujoco_model(urdf_path: str | os.PathLike, dt: float = 1e-3, gravity=PAPER_GRAVITY):
    """(mujoco module, MjModel) of a fixed-base URDF arm as Pinocchio models it.

    MuJoCo's URDF import keeps the ``<inertial>`` blocks and adds nothing to the joints
    (no damping, armature or friction loss: asserted).  Set here: gravity (m/s²),
    the RK4 integrator, timestep ``dt`` (s), and contacts and all other constraints
    (joint limits included) disabled, so that nothing acts but the applied forces.
    """
    import mujoco

    model = mujoco.MjModel.from_xml_path(str(urdf_path))
    model.opt.gravity[:] = gravity
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    model.opt.timestep = dt
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_CONTACT
    if model.dof_damping.any() or model.dof_armature.any() or model.dof_frictionloss.any():
        raise ValueError(f"{urdf_path}: MuJoCo's model has joint damping, armature or friction loss, "
                         "which the Pinocchio model does not")
    return mujoco, model


def mujoco_ctc_pid_loop(urdf_path: str | os.PathLike, duration: float = 40.0, dt: float = 1e-3, *,
                        disturbance: float = 0.5):
    """The paper run in MuJoCo with a numpy computed-torque PID (module doc).

    ``disturbance``: the amplitude of u_d, N·m (the paper's 0.5; 0 turns it off).
    Returns ``(log_q, log_u)``, each (N, 2), N = round(duration / dt): the joint angles
    (rad) and the commanded torque u (N·m) at t_k = k·dt, before step k.
    """
    mujoco, model = mujoco_model(urdf_path, dt)
    data = mujoco.MjData(model)
    kp, kd, ki = KP, KD, KI
    b, c = slow_factor(kp, kd, ki)            # (s + 8)²: b = 16, c = 64
    N = int(round(duration / dt))
    on2, on1 = (25.0, 30.0) if duration >= 30.0 else (0.5 * duration, 0.75 * duration)
    W, PH, DA = np.pi, np.array([np.pi / 2, 0.0]), float(disturbance)
    data.qpos[:] = (0.5, 0.0)
    data.qvel[:] = 0.0
    M = np.zeros((model.nv, model.nv))
    legacy_fullm = hasattr(data, "qM")          # older MuJoCo: mj_fullM(m, dst, d.qM); 4.x: (m, d, dst)
    log_q, log_u = np.empty((N, 2)), np.empty((N, 2))
    for k in range(N):
        t = k * dt
        # M(q) and the bias forces at this state: mj_step's RK4 leaves those of its last
        # stage in data, not those of the state it returns
        mujoco.mj_forward(model, data)
        q, v = data.qpos, data.qvel
        arg = W * t + PH
        s = np.sin(arg)
        e, ed = q - s, v - W * np.cos(arg)              # q_d = sin(arg), q̇_d = W cos(arg)
        if k == 0:                                      # bumpless start: z(0) = 0
            xi = -((kd - b) * ed + (kp - c) * e) / ki
        if legacy_fullm:
            mujoco.mj_fullM(model, M, data.qM)
        else:
            mujoco.mj_fullM(model, data, M)
        u = M @ (-W * W * s - kd * ed - kp * e - ki * xi) + data.qfrc_bias      # q̈_d = −W² sin(arg)
        log_q[k], log_u[k] = q, u
        K = np.array([0.6 if t >= on1 else 1.0, 0.5 if t >= on2 else 1.0])
        data.qfrc_applied[:] = K * u + DA * s           # u_d = DA sin(arg)
        mujoco.mj_step(model, data)
        xi = xi + dt * e
    return log_q, log_u


def main() -> int:
    path = PAPER_URDF
    mujoco_ctc_pid_loop(path, 0.05)
    w = time.perf_counter()
    log_q, _ = mujoco_ctc_pid_loop(path)
    wall = time.perf_counter() - w
    t = np.arange(len(log_q)) * 1e-3
    e = log_q - np.sin(np.pi * t[:, None] + np.array([np.pi / 2, 0.0]))
    print(f"MuJoCo + numpy ctc-pid, 40 s at 1 ms: {wall:.3f} s wall ({wall / len(t) * 1e6:.1f} us/step); "
          f"final |e| = {np.abs(e[-1]).max():.2e} rad")
    return 0


if __name__ == "__main__":
    sys.exit(main())
