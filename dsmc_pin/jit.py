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

What a kernel costs to call: about 0.2 µs, plus about 0.1 µs per array argument (numba
unboxes each one), whatever the arithmetic inside; so a stage passes few arrays (state
and constants packed in one array each, see ``controllers/dsmc.py``).

Two properties of numba's cache to know when editing kernels:

* a kernel's cache entry is invalidated when *its own* source file changes, not when a
  kernel it calls from another module does (the loop's ``_plant_inputs`` calls
  ``faults.fault_effect``; the baselines call ``baselines.sat_scalar``): after editing
  such a helper, delete the ``__pycache__/*.nbi``/``*.nbc`` files (or set
  ``NUMBA_CACHE_DIR`` to a fresh folder).  Installed packages are not affected;
* a cached kernel records the name of the module that defines it, so a user's kernel
  must live in a module imported under one name (not in a file that is also run as
  ``__main__``): ``examples/compiled_controller.py`` shows how.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numba

__all__ = ["kernel"]

F = TypeVar("F", bound=Callable[..., Any])


def kernel(fn: F) -> F:
    """Compile ``fn`` as a dsmc-pin kernel (see the module doc)."""
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn)  # type: ignore[return-value]
