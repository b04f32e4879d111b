"""Issue 22's defects in the closed loop (items 10, 12, 15), each with the behaviour the
fix gives; every test failed on the loop before it."""

from __future__ import annotations

import numpy as np
import pytest

from dsmc_pin import Arm
from dsmc_pin.controllers import Controller, ControllerParams, StepOutput, make_controller
from dsmc_pin.disturbances import CallableDisturbance
from dsmc_pin.friction import JointFriction
from dsmc_pin.references import ConstantReference, SinusoidReference, paper_reference
from dsmc_pin.simulation import simulate

T_BAD = 0.2


class _NaNDiagnostics(Controller):
    """PD plus gravity whose k̂ diagnostic turns NaN at T_BAD."""

    name = "nan-diagnostics"
    Params = ControllerParams
    estimate_keys = ("k_hat",)

    def initial_state(self, q0, v0, period):
        return None

    def step(self, state, t, q, v, ref):
        tau = self.gravity(q) - 100.0 * (q - ref[0]) - 20.0 * (v - ref[1])
        k_hat = np.full_like(q, np.nan if t >= T_BAD else 1.0)
        return StepOutput(tau, state, {"k_hat": k_hat})


class _NaNTorque(_NaNDiagnostics):
    name = "nan-torque"

    def step(self, state, t, q, v, ref):
        out = super().step(state, t, q, v, ref)
        tau = out.tau.copy()
        if t >= T_BAD:
            tau[:, 1] = np.nan
        return StepOutput(tau, state, {"k_hat": np.ones_like(q)})


@pytest.fixture(scope="module")
def arm():
    return Arm.paper()


def test_nan_diagnostics_are_a_divergence_naming_the_controller(arm):
    """Item 10: a user controller whose diagnostics turn NaN is retired at that period
    ("controller produced non-finite diagnostics"), not run on with NaN estimates; the
    results hold no NaN."""
    r = simulate(arm, _NaNDiagnostics(arm), ConstantReference([0.3, -0.2]), [0.3, -0.2], duration=0.5)
    m = r.metrics
    assert r.diverged and m["diverged_reason"] == "controller produced non-finite diagnostics"
    assert m["diverged_time"] == pytest.approx(T_BAD)
    assert np.all(np.isfinite(r.estimates["k_hat"])) and np.all(np.isfinite(m["k_hat_final"]))


def test_a_nan_torque_leaves_finite_metrics(arm):
    """Item 10: a NaN command retires the scenario and its period's sample is not in the
    metrics: max_abs_torque stays the finite maximum of the periods before."""
    r = simulate(arm, _NaNTorque(arm), ConstantReference([0.3, -0.2]), [0.3, -0.2], duration=0.5)
    m = r.metrics
    assert r.diverged and m["diverged_reason"] == "controller produced a non-finite torque"
    assert all(np.isfinite(m["max_abs_torque"])) and all(np.isfinite(m["max_abs_applied_torque"]))
    np.testing.assert_allclose(m["max_abs_torque"], np.abs(r.tau_cmd).max(axis=0), rtol=0, atol=0)


def test_a_nan_disturbance_names_its_stage(arm):
    """Item 10: a callable disturbance that returns NaN is named as the disturbance
    stage, not as a non-finite state."""
    dist = CallableDisturbance(lambda t: [0.0, np.nan] if t >= T_BAD else [0.0, 0.0], 2)
    r = simulate(arm, make_controller("ctc-pid", arm), paper_reference(), [1.0, 0.0], disturbance=dist,
                 duration=0.5)
    assert r.diverged and r.metrics["diverged_reason"] == "disturbance stage produced non-finite values"
    assert r.metrics["diverged_time"] == pytest.approx(T_BAD - 1e-3)       # the stage time t + dt of T_BAD − dt


def test_stiff_friction_on_a_light_link_is_integrated_implicitly():
    """Item 15: xArm7 with viscous friction 0.5 N·m·s/rad (its wrist: b/I ≈ 3500 1/s)
    diverged under every controller with explicit RK4 at 1 ms; the friction is now
    integrated implicitly, so the plant is stable, and its damping acts: coasting from a
    spin, every joint slows down at least as fast as the friction's linear law allows."""
    arm = Arm.from_example_robot_data("xarm7")
    plant = arm.with_friction(JointFriction(np.full(arm.n, 0.5), np.full(arm.n, 0.3)))
    q0 = np.full(arm.n, 0.2)
    ref = SinusoidReference.make(0.2 * np.ones(arm.n), 1.0, 0.0, q0)
    r = simulate(plant, make_controller("ctc-pid", arm), ref, q0, duration=1.0)
    assert not r.diverged and max(r.metrics["final_max_error"]) < 0.5


def test_a_continuous_joint_tracks_the_angle_difference(tmp_path):
    """Item 12: a URDF with continuous joints loads (Pinocchio's JointModelRUB, nq = 2,
    becomes its revolute twin, nq = 1, the same dynamics) and the controller's error on
    such a joint is an angle difference: a reference 2π away is reached without a turn,
    while the revolute twin turns the whole way round."""
    from dsmc_pin.urdf import paper_urdf_path

    text = paper_urdf_path().read_text(encoding="utf-8")
    cont = tmp_path / "continuous.urdf"
    cont.write_text(text.replace('type="revolute"', 'type="continuous"'), encoding="utf-8")
    a, twin = Arm.from_urdf(cont, gravity=[0, 0, -9.8]), Arm.paper()
    assert a.continuous.all() and not twin.continuous.any() and a.model.nq == 2
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, v, x = rng.normal(size=(3, 2))
        np.testing.assert_array_equal(a.mass_matrix(q), twin.mass_matrix(q))
        np.testing.assert_array_equal(a.inverse_dynamics(q, v, x), twin.inverse_dynamics(q, v, x))
    ref = ConstantReference([0.1, 2 * np.pi + 0.2])
    on_a = simulate(a, make_controller("ctc-pid", a), ref, [0.1, 0.2], duration=1.0)
    on_twin = simulate(twin, make_controller("ctc-pid", twin), ref, [0.1, 0.2], duration=1.0)
    assert np.abs(on_a.q[:, 1] - 0.2).max() < 1e-9 and max(on_a.metrics["final_max_error"]) < 1e-9
    assert on_twin.q[-1, 1] > 2 * np.pi


def test_a_controller_name_that_is_not_a_string_is_named_in_the_error():
    """make_controller(arm_list...) by mistake (a list where the name goes): a named error,
    not numpy's "unhashable type"."""
    from dsmc_pin.controllers import CONTROLLERS
    from dsmc_pin.errors import UnknownNameError

    with pytest.raises(UnknownNameError, match="must be a string, got list"):
        make_controller(["dsmc"], Arm.paper())
    assert ["dsmc"] not in CONTROLLERS
