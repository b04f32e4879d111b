"""The one place the compiled kernels are configured, cached and composed.

Every per-period rule of the closed loop (controllers, sensors, actuators and faults,
the integrators, recording, metrics, the divergence watch) is written once, as a numba
kernel, and called by single runs and batches alike.  ``kernel`` is the decorator they
all use:

* ``cache=True``: the machine code is cached on disk across runs and processes.  numba
  writes it beside the source (``__pycache__``) or, when that folder is read-only (a
  system site-packages), in the user's cache folder (``~/.cache/numba`` on Linux, or
  ``NUMBA_CACHE_DIR`` when set);
* ``error_model="numpy"``: a division by zero gives inf or NaN as numpy does, so a
  diverging scenario is caught by the loop's divergence watch, never by an exception;
* no ``fastmath``: IEEE arithmetic, so results are the same alone and in any batch, and
  the same from run to run.

**The cache is keyed by every kernel source it may inline.**  numba invalidates a cache
entry when the file that *defines* the kernel changes, not when a kernel it calls from
another module does (the loop inlines the stages' kernels from six modules).  So every
kernel made here carries a second stamp: a hash of the package's kernel sources (every
module of ``dsmc_pin`` that defines a kernel) and, for a loop bound to a user's kernels
(:func:`bind`), of the files those kernels come from.  An edit anywhere in them makes
every dependent entry miss and recompile (``tests/test_jit_cache.py`` edits a kernel in
a copy of the package and checks).

**Composition** (:func:`bind`): the closed loop's period is one Python function written
once (``dsmc_pin/loop.py``) whose stages are named globals (``CONTROLLER``,
``PLANT_STEP``, ...).  ``bind`` makes a new function with the same code and those names
bound to the chosen stage kernels, under a qualified name unique to the choice, and
compiles it; numba caches each choice on disk like any kernel.  This is how a new
controller or integrator joins the compiled loop without a second copy of the loop.

Kernels take and return plain arrays and NamedTuples of arrays (no Python objects), so
they also run in worker threads without the GIL (``nogil=True``).

**The first compilation** of a configuration takes seconds (the loop of one controller
and integrator, about 10-20 s); a line on stderr says so once per process (silence it
with ``DSMC_PIN_QUIET=1``).  Later runs load it from the cache in a fraction of a second.

A cached kernel records the name of the module that defines it, so a user's kernel must
live in a module imported under one name (not in a file that is also run as
``__main__``): ``examples/compiled_controller.py`` shows how.
"""

from __future__ import annotations

import hashlib
import os
import sys
import threading
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numba
from numba.core import caching, event

__all__ = ["kernel", "array_kernel", "bind", "kernel_stamp"]

F = TypeVar("F", bound=Callable[..., Any])

_PACKAGE = Path(__file__).resolve().parent
_STAMP: str | None = None
_STAMP_LOCK = threading.Lock()


def kernel_stamp() -> str:
    """A hash of the package's kernel sources: every ``dsmc_pin`` module that defines or
    binds a kernel (read once per process)."""
    global _STAMP
    with _STAMP_LOCK:
        if _STAMP is None:
            h = hashlib.sha256()
            for path in sorted(_PACKAGE.rglob("*.py")):
                text = path.read_bytes()
                if b"kernel" in text or b"bind(" in text or path.name == "jit.py":
                    h.update(str(path.relative_to(_PACKAGE)).encode())
                    h.update(b"\0")
                    h.update(text)
            _STAMP = h.hexdigest()[:16]
        return _STAMP


def _file_hash(path: str) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]
    except OSError:
        return "?"


class _StampedCache(caching.FunctionCache):
    """numba's function cache whose index also records ``extra`` (computed when first
    used): an entry saved under another stamp is not loaded (it is recompiled and
    replaced)."""

    def __init__(self, py_func, extra: Callable[[], str]):
        super().__init__(py_func)
        self._extra = extra
        self._stamped = False

    def _restamp(self) -> None:
        if not self._stamped:
            cf = self._cache_file
            self._cache_file = caching.IndexDataCacheFile(
                cache_path=self._cache_path, filename_base=self._impl.filename_base,
                source_stamp=(cf._source_stamp, self._extra()))
            self._stamped = True

    def load_overload(self, sig, target_context):
        self._restamp()
        return super().load_overload(sig, target_context)

    def save_overload(self, sig, data):
        self._restamp()
        return super().save_overload(sig, data)


def _stamped(dispatcher, extra: Callable[[], str]):
    dispatcher._cache = _StampedCache(dispatcher.py_func, extra)
    return dispatcher


#: numba's options for every kernel of the loop.  ``_nrt=False``: no reference counting
#: (and so no array allocation inside a kernel; scratch arrays are handed in).  With
#: numba's runtime on, every array passed to a function that is not inlined costs an
#: atomic increment and decrement of its reference count (measured: about 18 ns per
#: array per call); the loop's period hands each stage a NamedTuple of its arrays, some
#: hundred arrays through thirty calls a period, which cost more than the dynamics.
_OPTIONS = dict(cache=True, nogil=True, error_model="numpy", _nrt=False)


_njit: Any = numba.njit


def kernel(fn: F) -> F:
    """Compile ``fn`` as a dsmc-pin kernel (see the module doc): no allocation inside."""
    return _stamped(_njit(**_OPTIONS)(fn), kernel_stamp)


def array_kernel(fn: F) -> F:
    """Compile ``fn`` as a kernel that may allocate and return arrays (numba's runtime on),
    for the helpers called from Python only (never from the loop's kernels)."""
    return _stamped(_njit(cache=True, nogil=True, error_model="numpy")(fn), kernel_stamp)


def _outside_sources(globals_: dict) -> list[str]:
    """Source files of the bound kernels that are not the package's own."""
    files = set()
    for v in globals_.values():
        py = getattr(v, "py_func", None)
        f = getattr(getattr(py, "__code__", None), "co_filename", None)
        if f and not Path(f).resolve().is_relative_to(_PACKAGE):
            files.add(f)
    return sorted(files)


def bind(template: Callable, name: str, *, parallel: bool = False, inline: bool = False, **stages: Any):
    """The kernel of ``template``'s code with the globals ``stages`` bound (module doc).

    ``name`` must identify the choice of stages (it names the cache entry); the
    template's own globals stay visible.  ``parallel``: compile with numba's
    ``parallel=True`` (``prange`` runs on its thread pool).  ``inline``: numba inlines
    the kernel into its callers at the IR level (``inline="always"``): a call through
    which the loop's NamedTuple of some hundred arrays is passed every period then costs
    nothing (measured, the period and its plant stages: ctc-pid RK4 7.75 -> 6.75 µs per
    scenario-step, and the first compilation 23 s -> 12 s); it stays callable alone."""
    g = dict(template.__globals__)
    g.update(stages)
    fn = types.FunctionType(template.__code__, g, name, template.__defaults__, template.__closure__)
    fn.__qualname__ = name
    fn.__module__ = template.__module__
    fn.__doc__ = template.__doc__
    outside = _outside_sources(stages)

    def stamp() -> str:
        return kernel_stamp() + "".join(_file_hash(f) for f in outside)
    d = _njit(**_OPTIONS, parallel=parallel, inline="always" if inline else "never")(fn)
    return _stamped(d, stamp)


# ---------------------------------------------------------------------------- a line before compiling
class _CompileNotice(event.Listener):
    """Says on stderr, once per process, that the package's kernels are being compiled."""

    def __init__(self):
        self.depth = 0
        self.said = False
        self.t0 = 0.0

    @staticmethod
    def _ours(ev) -> bool:
        d = (ev.data or {}).get("dispatcher")
        mod = getattr(getattr(d, "py_func", None), "__module__", "") or ""
        return mod.startswith("dsmc_pin")

    def on_start(self, ev):
        if self.depth == 0 and not self.said and self._ours(ev) and not os.environ.get("DSMC_PIN_QUIET"):
            self.said = True
            self.t0 = time.perf_counter()
            print("dsmc-pin: compiling the simulation kernels for this configuration (once; cached on disk, "
                  "later runs start in a fraction of a second) ...", file=sys.stderr, flush=True)
        self.depth += 1

    def on_end(self, ev):
        self.depth -= 1


event.register("numba:compile", _CompileNotice())
