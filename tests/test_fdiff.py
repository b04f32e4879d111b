"""Finite differences shared by the dynamics tests (an independent reference for derivatives)."""

import numpy as np


def fd_jacobian(fun, x, h=1e-3):
    """∂fun/∂x by the five-point central stencil (error O(h⁴) + O(eps/h))."""
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((-fun(x + 2 * e) + 8 * fun(x + e) - 8 * fun(x - e) + fun(x - 2 * e)) / (12 * h))
    return np.array(cols).T


def test_stencil_is_fourth_order_on_a_known_jacobian():
    """The reference itself: ∂/∂x of (sin x0 · x1, x1³) against the exact Jacobian."""
    def f(x):
        return np.array([np.sin(x[0]) * x[1], x[1] ** 3])

    x = np.array([0.7, -1.3])
    exact = np.array([[np.cos(x[0]) * x[1], np.sin(x[0])], [0.0, 3 * x[1] ** 2]])
    e1 = np.abs(fd_jacobian(f, x, 1e-2) - exact).max()
    e2 = np.abs(fd_jacobian(f, x, 5e-3) - exact).max()
    assert e1 < 1e-7 and 12 < e1 / e2 < 20        # halving h divides the error by ~2⁴
