"""The package's one exception hierarchy.

Every error raised on purpose by dsmc-pin derives from :class:`DsmcError`, and each
subclass also inherits the matching built-in, so callers may catch either
``dsmc_pin.ModelError`` or plain ``ValueError``.
"""

from __future__ import annotations


class DsmcError(Exception):
    """Root of all errors raised by dsmc-pin."""


class ModelError(DsmcError, ValueError):
    """A robot model (URDF, example-robot-data arm) is unusable: bad inertia, bad joint, ..."""


class ModelFileError(ModelError, FileNotFoundError):
    """A URDF file (or a mesh directory) does not exist."""


class DimensionError(DsmcError, ValueError):
    """An array has the wrong shape or length."""


class ParameterError(DsmcError, ValueError):
    """A gain, time step, fault factor or other parameter is outside its allowed range."""


class UnknownNameError(DsmcError, KeyError):
    """A name (joint, controller, scenario, robot) is not known; the message lists valid names."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""


class ScenarioError(DsmcError, ValueError):
    """A scenario or campaign description (TOML file or dict) is malformed."""


class ResultFileError(DsmcError, ValueError):
    """A saved result file is truncated, inconsistent or holds non-finite values."""


class OutputError(DsmcError, OSError):
    """An output (folder or file) cannot be written: not a folder, read-only, full disk, locked by another run."""


class ViewerError(DsmcError, RuntimeError):
    """A viewer (meshcat server, browser replay) could not be started or reached."""


class SimulationDiverged(DsmcError, ArithmeticError):
    """A simulation left its bounds or produced non-finite values.

    Attributes
    ----------
    time : float
        Simulated time (s) of the first bad step.
    reason : str
        What went wrong (``"non-finite state"``, ``"|q| > 100 rad"`` ...).
    """

    def __init__(self, time: float, reason: str):
        super().__init__(f"simulation diverged at t = {time:.6g} s: {reason}")
        self.time = time
        self.reason = reason


def check_finite_positive(name: str, value, *, allow_zero: bool = False):
    """Return ``value`` as a float array after checking it is finite and > 0 (or >= 0).

    Raises :class:`ParameterError` naming ``name`` and the offending value.
    """
    import numpy as np

    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} must be finite, got {value!r}")
    bad = arr < 0 if allow_zero else arr <= 0
    if np.any(bad):
        rule = ">= 0" if allow_zero else "> 0"
        raise ParameterError(f"{name} must be {rule}, got {value!r}")
    return arr
