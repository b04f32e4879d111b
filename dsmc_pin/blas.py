"""numba's BLAS probe, answered without importing ``scipy.linalg``.

numba's first compilation or cache load in a process imports its array lowering, which
checks that BLAS is available by importing ``scipy.linalg.cython_blas``
(``numba.np.linalg.ensure_blas``).  Importing a submodule runs its package's
``__init__`` first, and ``scipy.linalg``'s imports SciPy's array-API layer, which reads
every attribute of numpy and so imports ``numpy.f2py`` among others: the largest part
of numba's start-up in a single run's process, for a module of which numba wants only
the C functions.  :func:`preload` loads that one extension module, from
SciPy's own folder and under its own name, before numba asks for it; numba then finds
it in ``sys.modules``.  Nothing else changes: the same shared library, the same BLAS
routines.  ``scipy.linalg`` still imports as usual if anything asks for it later (its
``cython_blas`` is then this module), but ``scipy.linalg.cython_blas`` is then not
bound as an attribute of ``scipy.linalg`` (Python binds a submodule onto its package
only when it loads it), so only the CLI's own process calls this (``dsmc_pin.cli.main``
from the command line), never an API user's.  The package's compiled code calls no BLAS; SciPy
is not a dependency of dsmc-pin (yourdfpy brings it): without it, nothing is done here
and numba says BLAS is absent, as before.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys
from pathlib import Path

__all__ = ["preload", "MODULE"]

#: The module numba's BLAS probe imports.
MODULE = "scipy.linalg.cython_blas"


def preload() -> bool:
    """Load :data:`MODULE` alone unless it or ``scipy.linalg`` is imported already;
    True if it is in ``sys.modules`` afterwards.  Any failure (no SciPy, another
    layout) leaves nothing behind, and numba's probe imports as it always did."""
    if MODULE in sys.modules or "scipy.linalg" in sys.modules:
        return MODULE in sys.modules
    try:
        scipy = importlib.util.find_spec("scipy")
        if scipy is None or scipy.origin is None:
            return False
        folder = Path(scipy.origin).parent / "linalg"
        path = next((folder / f"cython_blas{s}" for s in importlib.machinery.EXTENSION_SUFFIXES
                     if (folder / f"cython_blas{s}").is_file()), None)
        spec = None if path is None else importlib.util.spec_from_file_location(MODULE, path)
        if spec is None or spec.loader is None:
            return False
        module = importlib.util.module_from_spec(spec)
        sys.modules[MODULE] = module
        spec.loader.exec_module(module)
    except Exception:
        sys.modules.pop(MODULE, None)
        return False
    return True
