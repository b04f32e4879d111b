"""Pinocchio's ABA and RNEA called from compiled kernels (the native bridge).

A single scenario's period is small (a two-joint arm's ABA takes well under a
microsecond), so calling Pinocchio from Python costs more than the dynamics: each call
crosses the interpreter and Boost.Python.  The bridge (``bridge.cpp``, built by
``setup.py`` when a C++ compiler is there) lets a numba kernel call the same Pinocchio
functions directly, so the plant's RK4 step (four ABA) and the DSMC's period (three
RNEA) each become one kernel call.  Batches keep Pinocchio's ``ModelPool`` routines.

The bridge runs the very code the Python bindings run (Pinocchio's explicitly
instantiated ``aba``/``rnea`` in ``libpinocchio_default``), so results are identical
bit for bit.  It is used only if all of these hold, checked once when it loads:

* the compiled library is there (``pip install`` builds it; the build is optional);
* it was compiled against the Pinocchio version that is imported;
* ``DSMC_PIN_NATIVE`` is not ``0`` (an escape hatch, and how the tests run both paths);
* on a sample model, its ABA and RNEA equal ``pin.aba``/``pin.rnea`` exactly.

Otherwise :data:`STATUS` says why, and every caller takes the Python path.

Kernels call :data:`aba` and :data:`rnea` with integer addresses:
``aba(model, data, q.ctypes.data, v.ctypes.data, tau.ctypes.data, out.ctypes.data)``
(``model``, ``data`` from :func:`handle`; arrays float64, C-contiguous, of the model's
nq / nv).  numba resolves them by symbol name, so kernels that call them are cached on
disk like every other kernel.
"""

from __future__ import annotations

import ctypes
import importlib.machinery
import os
import weakref
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numba import types

__all__ = ["AVAILABLE", "STATUS", "Handle", "handle", "aba", "rnea", "crba", "integrate", "dintegrate"]

_ADDR = types.intp
#: out = ABA(q, v, τ) (WORLD convention) of the model at a :class:`Handle`.
aba: Any = types.ExternalFunction("dsmc_pin_native_aba", types.void(_ADDR, _ADDR, _ADDR, _ADDR, _ADDR, _ADDR))
#: out = RNEA(q, v, a) of the model at a :class:`Handle`.
rnea: Any = types.ExternalFunction("dsmc_pin_native_rnea", types.void(_ADDR, _ADDR, _ADDR, _ADDR, _ADDR, _ADDR))
#: out (nv, nv), both triangles = CRBA(q) (the joint-space inertia M(q)).
crba: Any = types.ExternalFunction("dsmc_pin_native_crba", types.void(_ADDR, _ADDR, _ADDR, _ADDR))
#: out (nq) = q ⊕ v (``pinocchio.integrate``), model only (no data).
integrate: Any = types.ExternalFunction("dsmc_pin_native_integrate", types.void(_ADDR, _ADDR, _ADDR, _ADDR))
#: out (nv, nv), row-major = ∂(q ⊕ v)/∂v (``pinocchio.dIntegrate``, ARG1).
dintegrate: Any = types.ExternalFunction("dsmc_pin_native_dintegrate", types.void(_ADDR, _ADDR, _ADDR, _ADDR))


def _library_path() -> Path | None:
    """The bridge built for this interpreter (its extension suffix: a source tree may
    hold the builds of several Pythons), or None."""
    here = Path(__file__).resolve().parent
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = here / f"_bridge{suffix}"
        if path.is_file():
            return path
    return None


def _load():
    """(library, status): the loaded bridge and "on", or None and why not (any failure
    to load it, a library without its symbols included, leaves the bridge off)."""
    if os.environ.get("DSMC_PIN_NATIVE", "1").strip() == "0":
        return None, "off: DSMC_PIN_NATIVE=0"
    path = _library_path()
    if path is None:
        return None, "off: the native bridge was not built (no C++ compiler at install?)"
    try:
        return _open(path)
    except Exception as e:                        # noqa: BLE001 (any failure: the bindings' path)
        return None, f"off: the native bridge at {path} does not load ({type(e).__name__}: {e})"


def _open(path: Path):
    """Load the library at ``path``, check its Pinocchio version, declare its functions
    and register its symbols with numba's LLVM (raises if it is not the bridge)."""
    lib = ctypes.PyDLL(str(path))                 # PyDLL: the GIL stays held (model lookup)
    lib.dsmc_pin_native_version.restype = ctypes.c_char_p
    built = lib.dsmc_pin_native_version().decode()
    if built != pin.__version__:
        return None, f"off: the native bridge was built for Pinocchio {built}, Pinocchio {pin.__version__} is imported"
    lib.dsmc_pin_native_model.argtypes = [ctypes.py_object]
    lib.dsmc_pin_native_model.restype = ctypes.c_void_p
    lib.dsmc_pin_native_data_new.argtypes = [ctypes.c_void_p]
    lib.dsmc_pin_native_data_new.restype = ctypes.c_void_p
    lib.dsmc_pin_native_data_free.argtypes = [ctypes.c_void_p]
    lib.dsmc_pin_native_data_free.restype = None
    for name in ("dsmc_pin_native_aba", "dsmc_pin_native_rnea"):
        getattr(lib, name).argtypes = [ctypes.c_void_p] * 6
        getattr(lib, name).restype = None
    for name in ("dsmc_pin_native_crba", "dsmc_pin_native_integrate", "dsmc_pin_native_dintegrate"):
        getattr(lib, name).argtypes = [ctypes.c_void_p] * 4
        getattr(lib, name).restype = None
    import llvmlite.binding as llvm

    llvm.load_library_permanently(str(path))     # numba's kernels find the symbols by name
    return lib, "on"


_LIB, STATUS = _load()


class Handle:
    """A Pinocchio model as the kernels see it: ``model`` and ``data`` are the addresses
    of the C++ model inside the ``pinocchio.Model`` (kept alive by this handle) and of a
    ``pinocchio.Data`` owned by it (freed with it).  One handle per model; like a
    ``pinocchio.Data``, it serves one thread at a time."""

    def __init__(self, model: pin.Model):
        assert _LIB is not None
        address = _LIB.dsmc_pin_native_model(model)
        if not address:
            raise TypeError(f"not a pinocchio.Model: {type(model).__name__}")
        #: The pinocchio.Model this handle reads (kept alive by it).
        self.of = model
        self.model = int(address)
        self.data = int(_LIB.dsmc_pin_native_data_new(address))
        self._free = weakref.finalize(self, _LIB.dsmc_pin_native_data_free, self.data)
        self.nq, self.nv = model.nq, model.nv

    def aba(self, q, v, tau) -> np.ndarray:
        """ABA through the bridge, from Python (for checks)."""
        return self._call(_LIB.dsmc_pin_native_aba, q, v, tau)

    def rnea(self, q, v, a) -> np.ndarray:
        """RNEA through the bridge, from Python (for checks)."""
        return self._call(_LIB.dsmc_pin_native_rnea, q, v, a)

    def crba(self, q) -> np.ndarray:
        """M(q) through the bridge, from Python (for checks)."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        out = np.empty((self.nv, self.nv))
        _LIB.dsmc_pin_native_crba(self.model, self.data, q.ctypes.data, out.ctypes.data)
        return out

    def integrate(self, q, v) -> np.ndarray:
        """q ⊕ v through the bridge, from Python (for checks)."""
        q, v = (np.ascontiguousarray(a, dtype=np.float64) for a in (q, v))
        out = np.empty(self.nq)
        _LIB.dsmc_pin_native_integrate(self.model, q.ctypes.data, v.ctypes.data, out.ctypes.data)
        return out

    def dintegrate(self, q, v) -> np.ndarray:
        """∂(q ⊕ v)/∂v through the bridge, from Python (for checks)."""
        q, v = (np.ascontiguousarray(a, dtype=np.float64) for a in (q, v))
        out = np.empty((self.nv, self.nv))
        _LIB.dsmc_pin_native_dintegrate(self.model, q.ctypes.data, v.ctypes.data, out.ctypes.data)
        return out

    def _call(self, fn, x, y, z) -> np.ndarray:
        x, y, z = (np.ascontiguousarray(a, dtype=np.float64) for a in (x, y, z))
        if x.shape != (self.nq,) or y.shape != (self.nv,) or z.shape != (self.nv,):
            raise ValueError(f"expected shapes ({self.nq},), ({self.nv},), ({self.nv},); "
                             f"got {x.shape}, {y.shape}, {z.shape}")
        out = np.empty(self.nv)
        fn(self.model, self.data, x.ctypes.data, y.ctypes.data, z.ctypes.data, out.ctypes.data)
        return out


def _self_check() -> str:
    """The bridge's ABA and RNEA against the bindings' on a sample model, exactly ("on"),
    or why the bridge is off."""
    try:
        return _compare_on_sample()
    except Exception as e:                        # noqa: BLE001 (any failure: the bindings' path)
        return f"off: the native bridge's self-check failed ({type(e).__name__}: {e})"


def _compare_on_sample() -> str:
    model = pin.buildSampleModelManipulator()
    h = Handle(model)
    data = model.createData()
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
        v, x = rng.normal(size=(2, model.nv))
        if not (np.array_equal(h.aba(q, v, x), pin.aba(model, data, q, v, x, pin.Convention.WORLD))
                and np.array_equal(h.rnea(q, v, x), pin.rnea(model, data, q, v, x))):
            return "off: the native bridge's ABA/RNEA differ from Pinocchio's bindings on a sample model"
        M = np.array(pin.crba(model, data, q))
        M = np.triu(M) + np.triu(M, 1).T
        if not (np.array_equal(h.crba(q), M) and np.array_equal(h.integrate(q, v), pin.integrate(model, q, v))
                and np.array_equal(h.dintegrate(q, v), pin.dIntegrate(model, q, v, pin.ARG1))):
            return "off: the native bridge's CRBA/integrate differ from Pinocchio's bindings on a sample model"
    return "on"


if _LIB is not None:
    STATUS = _self_check()
    if STATUS != "on":
        _LIB = None

#: Whether kernels may call :data:`aba` and :data:`rnea` (see :data:`STATUS`).
AVAILABLE = _LIB is not None

# ---------------------------------------------------------------------------- without the bridge
# The same five C functions, implemented in Python through the bindings and registered
# under the bridge's symbol names when it is off: the kernels call Pinocchio one way
# only, through these symbols, and without the bridge each call leaves the kernel for
# Python (ctypes takes the GIL; about 5-10 µs a call).  "Addresses" are then keys of
# the dictionaries below (:class:`PyHandle`), and the numbers are those of the bindings.
_PY_MODELS: dict[int, Any] = {}
_PY_DATAS: dict[int, Any] = {}
_PY_KEYS = iter(range(1, 1 << 62))
_PY_LOCK = __import__("threading").Lock()


def _doubles(addr: int, size: int) -> np.ndarray:
    return np.ctypeslib.as_array((ctypes.c_double * size).from_address(addr))


def _py_rnea(m, d, q, v, a, out):
    model = _PY_MODELS[m]
    nq, nv = model.nq, model.nv
    _doubles(out, nv)[:] = pin.rnea(model, _PY_DATAS[d], _doubles(q, nq), _doubles(v, nv), _doubles(a, nv))


def _py_aba(m, d, q, v, tau, out):
    model = _PY_MODELS[m]
    nq, nv = model.nq, model.nv
    _doubles(out, nv)[:] = pin.aba(model, _PY_DATAS[d], _doubles(q, nq), _doubles(v, nv), _doubles(tau, nv),
                                   pin.Convention.WORLD)


def _py_crba(m, d, q, out):
    model = _PY_MODELS[m]
    M = np.array(pin.crba(model, _PY_DATAS[d], _doubles(q, model.nq)))
    _doubles(out, model.nv * model.nv)[:] = (np.triu(M) + np.triu(M, 1).T).reshape(-1)


def _py_integrate(m, q, v, out):
    model = _PY_MODELS[m]
    _doubles(out, model.nq)[:] = pin.integrate(model, _doubles(q, model.nq), _doubles(v, model.nv))


def _py_dintegrate(m, q, v, out):
    model = _PY_MODELS[m]
    J = pin.dIntegrate(model, _doubles(q, model.nq), _doubles(v, model.nv), pin.ARG1)
    _doubles(out, model.nv * model.nv)[:] = np.asarray(J).reshape(-1)


_PY_FUNCTIONS: list = []


def _register_python_bridge() -> None:
    import llvmlite.binding as llvm

    for name, fn, nargs in (("dsmc_pin_native_rnea", _py_rnea, 6), ("dsmc_pin_native_aba", _py_aba, 6),
                            ("dsmc_pin_native_crba", _py_crba, 4), ("dsmc_pin_native_integrate", _py_integrate, 4),
                            ("dsmc_pin_native_dintegrate", _py_dintegrate, 4)):
        cb = ctypes.CFUNCTYPE(None, *([ctypes.c_ssize_t] * nargs))(fn)
        _PY_FUNCTIONS.append(cb)
        llvm.add_symbol(name, ctypes.cast(cb, ctypes.c_void_p).value)


class PyHandle:
    """A :class:`Handle` for the path without the bridge: ``model`` and ``data`` are
    keys of the Python registry that the stand-in functions read."""

    def __init__(self, model: pin.Model):
        with _PY_LOCK:
            self.model, self.data = next(_PY_KEYS), next(_PY_KEYS)
        _PY_MODELS[self.model] = model
        _PY_DATAS[self.data] = model.createData()
        self.of = model
        self.nq, self.nv = model.nq, model.nv
        self._free = weakref.finalize(self, _forget, self.model, self.data)


def _forget(m: int, d: int) -> None:
    _PY_MODELS.pop(m, None)
    _PY_DATAS.pop(d, None)


if not AVAILABLE:
    _register_python_bridge()


def handle(model: pin.Model) -> Handle | PyHandle:
    """A new handle of ``model`` for kernels: a :class:`Handle` (the native bridge) or,
    when it is off (:data:`STATUS`), a :class:`PyHandle` (the same calls through Python).
    Its owner keeps it; like a ``pinocchio.Data``, it serves one thread at a time."""
    # _LIB, not AVAILABLE: the kernels call whichever implementation was registered with
    # their symbols when this module loaded (the bridge, or the Python stand-ins), and a
    # handle must be of that kind whatever a caller later sets AVAILABLE to.
    return Handle(model) if _LIB is not None else PyHandle(model)
