"""Plain-numpy reference implementations the tests compare the compiled kernels with.

Test-only: nothing in ``dsmc_pin`` imports them.  Each reference is written directly
from the equations of its module's docstring, with numpy array operations (no numba),
so that a kernel and its reference agreeing is evidence that both follow the equations.
"""
