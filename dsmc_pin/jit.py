"""The one place the compiled kernels are configured.

Every per-period rule of the closed loop (controllers, sensors, actuators and faults,
the integrator's stage combination, recording and metrics) is written once, as a numba
kernel on (B, n) arrays, and called by single runs and batches alike.  ``kernel`` is the
decorator they all use:

* ``cache=True``: the machine code is cached on disk across runs and processes.  numba
  writes it beside the source (``__pycache__``) or, when that folder is read-only (a
  system site-packages), in the user's cache folder (``~/.cache/numba`` on Linux, or
  ``NUMBA_CACHE_DIR`` when set);
* ``error_model="numpy"``: a division by zero gives inf or NaN as numpy does, so a
  diverging scenario is caught by the loop's divergence test, never by an exception;
* no ``fastmath``: IEEE arithmetic, so results are the same alone and in any batch, and
  the same from run to run.

Kernels take and return plain arrays (no Python objects), so they also run in
worker threads without the GIL (``nogil=True``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numba

__all__ = ["kernel"]

F = TypeVar("F", bound=Callable[..., Any])


def kernel(fn: F) -> F:
    """Compile ``fn`` as a dsmc-pin kernel (see the module doc)."""
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)  # type: ignore[no-any-return]
