"""The finite-difference reference shared by the dynamics tests (``helpers.fd_jacobian``), itself checked."""

import numpy as np
import pytest
from helpers import fd_jacobian, synthetic_result

from dsmc_pin import Arm


def test_stencil_is_fourth_order_on_a_known_jacobian():
    """The reference itself: ∂/∂x of (sin x0 · x1, x1³) against the exact Jacobian."""
    def f(x):
        return np.array([np.sin(x[0]) * x[1], x[1] ** 3])

    x = np.array([0.7, -1.3])
    exact = np.array([[np.cos(x[0]) * x[1], np.sin(x[0])], [0.0, 3 * x[1] ** 2]])
    e1 = np.abs(fd_jacobian(f, x, 1e-2) - exact).max()
    e2 = np.abs(fd_jacobian(f, x, 5e-3) - exact).max()
    assert e1 < 1e-7 and 12 < e1 / e2 < 20        # halving h divides the error by ~2⁴


def test_synthetic_result_is_its_closed_form():
    """The replay tests' input: q − q_d = 0.05 sin(3 w t), each fault active on [onset, end)."""
    arm = Arm.paper()
    r = synthetic_result(arm, duration=2.0, dt=0.01, faults=((1, 0.5, 1.5), (0, 1.0, None)))
    w = 1.0 + 0.3 * np.arange(arm.n)
    np.testing.assert_allclose(r.q - r.q_ref, 0.05 * np.sin(3 * np.outer(r.t, w)), atol=1e-14)
    np.testing.assert_array_equal(r.fault_active[:, 0], (r.t >= 0.5) & (r.t < 1.5))
    np.testing.assert_array_equal(r.fault_active[:, 1], r.t >= 1.0)
    assert r.fault_joints.tolist() == [1, 0] and r.t[-1] == pytest.approx(2.0)
    with pytest.raises(AssertionError):
        synthetic_result(arm, faults=((5, 1.0, None),))
