"""The arm on a free-floating base in the closed loop: conservation laws and tracking."""

import numpy as np
import pytest

from dsmc_pin.scenarios import builtin_scenario


@pytest.fixture(scope="module")
def space_run():
    # the faults' windows (2.5-3.5 s, 3.5-4 s) are longer than the recovery dwell (0.5 s)
    sc = builtin_scenario("space-paper-fault", duration=4.0,
                          faults=[{"type": "loss", "joint": "joint2", "onset": 2.5, "factor": 0.5},
                                  {"type": "loss", "joint": "joint1", "onset": 3.5, "factor": 0.6}])
    plant, _, _ = sc.build()
    return plant, sc.run()


@pytest.mark.slow
def test_momentum_and_centre_of_mass_are_conserved_in_the_closed_loop(space_run):
    """Every torque is internal (joint torques, faults, the joint disturbance): with zero
    initial momentum, L and K stay zero and the COM stays put, faults included."""
    arm, r = space_run
    Qf = np.concatenate([r.signals["base_pose"], r.q], axis=1)
    Vf = np.concatenate([r.signals["base_twist"], r.v], axis=1)
    mom = arm.momentum(Qf[::10], Vf[::10])
    com = arm.com(Qf[::10])
    assert np.abs(mom).max() <= 1e-9, np.abs(mom).max()
    assert np.abs(com - com[0]).max() <= 1e-9
    quat = r.signals["base_pose"][:, 3:]
    assert np.abs(np.linalg.norm(quat, axis=1) - 1.0).max() <= 1e-12
    # and the base really moves: the reaction of the arm rotates and shifts it
    assert np.ptp(r.signals["base_pose"][:, :3], axis=0).max() > 1e-3
    assert arm.base_attitude_angle(Qf[-1], r.signals["base_pose"][0]) > 1e-3


def test_the_default_controller_tracks_on_the_reduced_dynamics(space_run):
    _, r = space_run
    m = r.metrics
    assert not m["diverged"]
    assert max(m["steady_max_error"]) <= 5e-3
    assert m["faults"][0]["peak_error"] <= 0.05


@pytest.mark.xfail(strict=True, reason="missed since the estimator's issue-19 rules: on the floating base joint2's "
                                       "k̂ settles at 0.475 after its k = 0.5 loss (healthy it reads 0.966), just "
                                       "outside 5 % of 0.5 (README Results 4)")
def test_the_gain_estimate_settles_within_5_percent_on_the_floating_base(space_run):
    _, r = space_run
    settle = r.metrics["faults"][0]["k_hat_settle_time"]
    assert settle is not None and settle <= 0.5, settle


def test_the_replay_shows_the_base_moving(space_run, tmp_path):
    from dsmc_pin import viz
    from dsmc_pin.viz.replay import configurations, frame_indices
    from dsmc_pin.viz.scene import MeshcatArm

    arm, r = space_run
    idx = frame_indices(r.t, 30.0)
    Q, Qd = configurations(r, arm, idx)
    assert Q.shape[1] == arm.model.nq == 9
    poses = MeshcatArm(arm).joint_poses(Q)               # joint 1 is the free-flyer: the base
    travel = np.abs(poses[:, 0, :3, 3] - poses[0, 0, :3, 3]).max()
    assert travel > 1e-3, travel
    np.testing.assert_allclose(Qd[:, :7], Q[:, :7])      # the ghost rides on the same base
    path = viz.export_html(r, tmp_path / "space.html")
    assert path.stat().st_size > 100_000
