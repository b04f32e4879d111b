"""The position fault: a locked joint, against Pinocchio's reduced model."""

import numba
import numpy as np
import pinocchio as pin
import pytest

from dsmc_pin.arm import Arm
from dsmc_pin.controllers import Controller, StepOutput
from dsmc_pin.faults import LockedJoint, LossOfEffectiveness, fault_from_dict
from dsmc_pin.integrators import WORK_ROWS
from dsmc_pin.plant import accel_row, lock_impulse_row, plant_args
from dsmc_pin.references import ConstantReference
from dsmc_pin.simulation import simulate


@pytest.fixture(scope="module")
def ur5():
    return Arm.from_example_robot_data("ur5")


@numba.njit
def _accel(P, q, v, tau, lock, out, lam):
    accel_row(P, 0, q, v, tau, lock, True, out, lam)


@numba.njit
def _impulse(P, lock):
    lock_impulse_row(P, 0, 0, lock)


def _reduced(arm, locked, q):
    jids = [arm.model.getJointId(arm.joint_names[j]) for j in locked]
    return pin.buildReducedModel(arm.model, jids, q)


@pytest.mark.parametrize("locked", [[1], [0, 3], [5]])
@pytest.mark.slow
def test_constrained_acceleration_equals_the_reduced_model(ur5, locked):
    rng = np.random.default_rng(len(locked))
    n = ur5.n
    P = plant_args(ur5, np.zeros((1, n)), np.zeros((1, n)), 3, 1e-3, 1, WORK_ROWS)
    mask = np.zeros(n, dtype=np.bool_)
    mask[locked] = True
    free = [j for j in range(n) if j not in locked]
    for _ in range(5):
        q, v, tau = rng.uniform(-2, 2, n), rng.normal(size=n), rng.normal(scale=5.0, size=n)
        v[locked] = 0.0
        a, lam = np.empty((1, n)), np.zeros((1, n))
        _accel(P, q, v, tau, mask, a[0], lam[0])
        red = _reduced(ur5, locked, q)
        a_red = pin.aba(red, red.createData(), q[free], v[free], tau[free])
        np.testing.assert_allclose(a[0, free], a_red, rtol=1e-10, atol=1e-10)
        np.testing.assert_array_equal(a[0, locked], 0.0)
        # the reaction is what holds the locked joints: RNEA(q, v, a) − τ on them
        full = pin.rnea(ur5.model, ur5.data, q, v, a[0])
        np.testing.assert_allclose(lam[0, locked], (full - tau)[locked], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(full[free], tau[free], atol=1e-9)


def test_lock_impulse_stops_the_joint_and_conserves_the_constrained_momentum(ur5):
    """The impulse μ on the locked joint leaves M q̇⁺ − M q̇ = e_L μ: the free joints'
    generalized momentum is unchanged by the lock (a pure constraint impulse)."""
    rng = np.random.default_rng(3)
    q, v = rng.uniform(-2, 2, ur5.n), rng.normal(size=ur5.n)
    P = plant_args(ur5, q[None].copy(), v[None].copy(), 3, 1e-3, 1, WORK_ROWS)
    mask = np.zeros(ur5.n, dtype=np.bool_)
    mask[2] = True
    _impulse(P, mask)
    v1 = P.V[0]
    assert v1[2] == 0.0
    M = ur5.mass_matrix(q)
    dp = M @ (v1 - v)
    np.testing.assert_allclose(np.delete(dp, 2), 0.0, atol=1e-10)


class _Hold(Controller):
    name = "test-hold"

    def initial_state(self, q0, v0, period):
        return None

    def step(self, state, t, q, v, ref):
        return StepOutput(self.arm.rnea_batch(q, np.zeros_like(q), np.zeros_like(q)) + 3.0 * (ref[0] - q), state, {})


def test_a_locked_joint_holds_its_angle_whatever_the_torque():
    arm = Arm.paper()
    r = simulate(arm, _Hold(arm), ConstantReference([1.0, -0.5]), [0.2, 0.3], duration=1.0,
                 faults=[LockedJoint(0, 0.3), LossOfEffectiveness(0, 0.0, factor=0.7)])
    after = r.t >= 0.3 - 1e-9
    i = np.argmax(after)
    np.testing.assert_allclose(r.q[after, 0], r.q[i, 0], atol=1e-12)
    np.testing.assert_allclose(r.v[after][1:, 0], 0.0, atol=1e-12)   # sample 0.3 s is before the impulse
    assert np.ptp(r.q[after, 1]) > 0.05                 # the other joint still moves
    lock = r.signals["lock_torque"]
    assert np.all(lock[~after] == 0.0) and np.abs(lock[after, 0]).max() > 1.0
    assert r.metrics["faults"][0]["type"] == "locked"
    assert fault_from_dict({"type": "locked", "joint": "joint1", "onset": 2.0}).kind == "locked"


def test_a_locked_joint_on_a_floating_base_is_refused():
    from dsmc_pin.errors import ParameterError
    from dsmc_pin.floating import space_paper

    arm = space_paper()
    with pytest.raises(ParameterError, match="floating"):
        simulate(arm, _Hold(arm), ConstantReference([0.0, 0.0]), [0.0, 0.0], duration=0.01,
                 faults=[LockedJoint(0, 0.0)])
