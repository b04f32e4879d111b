"""Plain-numpy reference implementations the compiled kernels are compared with.

Written with whole-array numpy operations, which broadcast silently: a reference fed a
(n,) array where the kernels take (B, n), or an integer array, would compute something
else and the comparison would prove nothing.  :func:`check_rows` asserts what every
reference relies on.
"""

import numpy as np


def check_rows(B: int, n: int, *arrays) -> None:
    """Every array is (B, n) of floats: what the kernels are given."""
    for x in arrays:
        assert isinstance(x, np.ndarray) and x.shape == (B, n), (getattr(x, "shape", type(x)), (B, n))
        assert x.dtype.kind == "f", x.dtype
