"""The finite-difference reference shared by the dynamics tests (``helpers.fd_jacobian``), itself checked."""

import numpy as np
from helpers import fd_jacobian


def test_stencil_is_fourth_order_on_a_known_jacobian():
    """The reference itself: ∂/∂x of (sin x0 · x1, x1³) against the exact Jacobian."""
    def f(x):
        return np.array([np.sin(x[0]) * x[1], x[1] ** 3])

    x = np.array([0.7, -1.3])
    exact = np.array([[np.cos(x[0]) * x[1], np.sin(x[0])], [0.0, 3 * x[1] ** 2]])
    e1 = np.abs(fd_jacobian(f, x, 1e-2) - exact).max()
    e2 = np.abs(fd_jacobian(f, x, 5e-3) - exact).max()
    assert e1 < 1e-7 and 12 < e1 / e2 < 20        # halving h divides the error by ~2⁴
