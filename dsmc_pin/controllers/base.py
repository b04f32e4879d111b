"""What every controller is: explicit state in, torque and new state out.

A controller object holds its arm model (which may differ from the plant's: model
mismatch) and its validated parameters, and nothing that changes.  Its evolving state
(integrated torque, estimates, the previous measurement) lives in an immutable state
object that the simulator owns and passes back in at every control period.

All arrays carry a leading batch axis B (B = 1 for a single simulation), so the same
mathematics serves the single-scenario simulator and the batched engine.  The
controller sees only the measured q, q̇, the time and its reference; anything else
(the acceleration, the fault factors, the disturbance) it estimates.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from typing import Any, ClassVar, NamedTuple

import numpy as np

from ..errors import ParameterError
from ..signals import as_joint_array

__all__ = ["Controller", "ControllerParams", "StepOutput", "sat", "joint_constant"]


_MINUS_ONE, _ONE = np.array(-1.0), np.array(1.0)


def sat(x: np.ndarray, width: np.ndarray) -> np.ndarray:
    """The saturation function of eq. (14): x/δ inside |x| <= δ, sign(x) outside."""
    # min(max(·, −1), 1) is what np.clip computes (NaN included), without its
    # Python-level dispatch, which costs more than the arithmetic on small arrays.
    return np.minimum(np.maximum(x / width, _MINUS_ONE), _ONE)


def joint_constant(value, B: int, n: int) -> np.ndarray:
    """A gain (scalar, (n,) or (B, n)) as a contiguous (B, n) array.

    Operating on arrays of one shape skips numpy's broadcasting set-up, which on
    small batches costs as much as the arithmetic; the values are unchanged.
    """
    return np.ascontiguousarray(np.broadcast_to(np.asarray(value, dtype=float), (B, n)))


class StepOutput(NamedTuple):
    """What :meth:`Controller.step` returns."""

    tau: np.ndarray          # (B, n) commanded torque for the next control period, N·m
    state: Any               # the controller's new state
    diagnostics: dict        # name -> (B, n): sliding variables, estimates


@dataclasses.dataclass(frozen=True)
class ControllerParams:
    """Base of the frozen, validated parameter sets.

    Subclasses declare fields and the class attributes ``_positive`` (fields that must
    be > 0 per joint), ``_nonnegative`` (>= 0) and ``_negative`` (< 0).  Scalars
    broadcast to all joints; :meth:`for_joints` returns a copy whose joint fields are
    arrays of shape (n,) (or (B, n) after :meth:`stack`).
    """

    _positive: ClassVar[tuple[str, ...]] = ()
    _nonnegative: ClassVar[tuple[str, ...]] = ()
    _negative: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self):
        for name in self._positive + self._nonnegative + self._negative:
            raw = getattr(self, name)
            try:
                if isinstance(raw, bool) or (isinstance(raw, (list, tuple)) and any(isinstance(x, bool) for x in raw)):
                    raise TypeError
                value = np.asarray(raw, dtype=float)
            except (TypeError, ValueError):
                raise ParameterError(f"{type(self).__name__}.{name} must be a number or one number per joint, "
                                     f"got {raw!r}") from None
            if not np.all(np.isfinite(value)):
                raise ParameterError(f"{type(self).__name__}.{name} must be finite, got {getattr(self, name)!r}")
            if name in self._positive and np.any(value <= 0):
                raise ParameterError(f"{type(self).__name__}.{name} must be > 0, got {getattr(self, name)!r}")
            if name in self._nonnegative and np.any(value < 0):
                raise ParameterError(f"{type(self).__name__}.{name} must be >= 0, got {getattr(self, name)!r}")
            if name in self._negative and np.any(value >= 0):
                raise ParameterError(f"{type(self).__name__}.{name} must be < 0, got {getattr(self, name)!r}")

    @classmethod
    def joint_fields(cls) -> tuple[str, ...]:
        return cls._positive + cls._nonnegative + cls._negative

    def for_joints(self, n: int) -> "ControllerParams":
        """A copy with every per-joint gain an array of n entries (checked)."""
        changes = {name: as_joint_array(f"{type(self).__name__}.{name}", getattr(self, name), n)
                   for name in self.joint_fields()}
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = np.asarray(v).tolist() if isinstance(v, (np.ndarray, list, tuple)) else v
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "ControllerParams":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            from ..errors import UnknownNameError

            raise UnknownNameError(f"unknown parameter(s) {unknown} for {cls.__name__}; valid: {sorted(names)}")
        return cls(**d)

    @staticmethod
    def stack(items: list["ControllerParams"]) -> "ControllerParams":
        """One parameter set holding per-scenario gains, shape (B, n), for a batch.

        Non-gain fields (flags, times) must be equal across the batch.
        """
        first = items[0]
        if all(p is first for p in items):   # one controller shared by the whole batch
            return first
        for other in items[1:]:
            if type(other) is not type(first):
                raise ParameterError("a batch must use one controller type")
            for f in dataclasses.fields(first):
                if f.name not in first.joint_fields() and not _same(getattr(other, f.name), getattr(first, f.name)):
                    raise ParameterError(f"batched scenarios must share {f.name!r} "
                                         f"({getattr(first, f.name)!r} vs {getattr(other, f.name)!r})")
        changes = {}
        for name in first.joint_fields():
            arrays = [np.asarray(getattr(p, name), dtype=float) for p in items]
            if all(np.array_equal(a, arrays[0]) for a in arrays):
                continue
            changes[name] = np.stack(arrays)
        return dataclasses.replace(first, **changes) if changes else first


class Controller(ABC):
    """Base class.  Subclasses set ``name`` and ``Params`` and implement the two methods."""

    name: ClassVar[str] = "controller"
    Params: ClassVar[type[ControllerParams]] = ControllerParams
    #: Diagnostics this controller reports as estimates (k̂, û_d) rather than sliding variables.
    estimate_keys: ClassVar[tuple[str, ...]] = ()

    def __init__(self, arm, params: ControllerParams | None = None, **overrides):
        if params is None:
            params = self.Params(**overrides)
        elif overrides:
            params = dataclasses.replace(params, **overrides)
        if not isinstance(params, self.Params):
            raise ParameterError(f"{type(self).__name__} needs {self.Params.__name__}, got {type(params).__name__}")
        self.arm = arm
        self.n = arm.n
        self.params = params.for_joints(arm.n) if _is_unstacked(params) else params

    @abstractmethod
    def initial_state(self, q0: np.ndarray, v0: np.ndarray, period: float) -> Any:
        """The state before the first control period; q0, v0 of shape (B, n) (measured)."""

    @abstractmethod
    def step(self, state, t: float, q: np.ndarray, v: np.ndarray, ref: tuple) -> StepOutput:
        """One control period at time t (s): measured q, q̇ (B, n) and reference (q_d, q̇_d, q̈_d)."""

    def _constants(self, T: float, B: int, build):
        """``build(params, T, B, n)``, computed once per (params, T, B), kept on the controller.

        The controllers precompute per-run constants this way (sums and products of
        gains, exp(−T/τ) factors, gains broadcast to (B, n)): the parameters are
        frozen, so the memo is a pure function of them, and every number equals the
        one the inline expression would give.
        """
        memo = self.__dict__.get("_memo")
        if memo is None or memo[0] is not self.params:
            memo = self.__dict__["_memo"] = (self.params, {})
        key = (T, B)
        c = memo[1].get(key)
        if c is None:
            c = memo[1][key] = build(self.params, T, B, self.n)
        return c

    def describe(self) -> dict:
        return {"name": self.name, "params": self.params.to_dict()}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.arm.name!r}, {self.params})"


def _same(a, b) -> bool:
    # Non-gain fields may be arrays (PrintedParams.d_hat0): ``!=`` would be ambiguous.
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(a, b)
    return a == b


def _is_unstacked(params: ControllerParams) -> bool:
    return all(np.ndim(getattr(params, f)) <= 1 for f in params.joint_fields())
