"""Plain-numpy reference implementations the compiled kernels are compared with.

Written with whole-array numpy operations, which broadcast silently: a reference fed a
(n,) array where the kernels take (B, n), or an integer array, would compute something
else and the comparison would prove nothing.  :func:`check_rows` asserts what every
reference relies on; :func:`assert_same_result` is the bit-for-bit comparison of two
recorded runs (the native bridge's path against the Python path).
"""

import numpy as np


def check_rows(B: int, n: int, *arrays) -> None:
    """Every array is (B, n) of floats: what the kernels are given."""
    for x in arrays:
        assert isinstance(x, np.ndarray) and x.shape == (B, n), (getattr(x, "shape", type(x)), (B, n))
        assert x.dtype.kind == "f", x.dtype


def assert_same_result(a, b) -> None:
    """Two recorded results of one scenario are the same, bit for bit: histories,
    estimates, sliding variables, signals and the main metrics."""
    for name in ("t", "q", "v", "tau_cmd", "tau_applied", "fault_active"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    for group in ("estimates", "sliding", "signals"):
        ga, gb = getattr(a, group), getattr(b, group)
        assert ga.keys() == gb.keys(), group
        for key in ga:
            assert np.array_equal(ga[key], gb[key]), (group, key)
    ma, mb = a.meta["metrics"], b.meta["metrics"]
    for key in ("rms_error", "steady_max_error", "final_max_error", "max_abs_torque", "k_hat_final", "faults",
                "diverged", "diverged_time", "diverged_reason", "outcome"):
        assert ma.get(key) == mb.get(key), key
