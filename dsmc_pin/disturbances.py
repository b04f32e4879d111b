"""External disturbance torques u_d(t) of eq. (1).

A disturbance is any object with ``value(t) -> array (n,)`` (or (B, n) for a batch),
in N·m, evaluated by the simulator at the integrator's stage times.  The paper's
Section 4 disturbance is :func:`paper_disturbance`: u_d = [0.5 cos πt, 0.5 sin πt].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .errors import DimensionError, ParameterError
from .signals import BlockNoise, Sinusoid, as_joint_array

__all__ = ["NoDisturbance", "SinusoidDisturbance", "ConstantDisturbance", "CallableDisturbance",
           "RandomDisturbance", "SumDisturbance", "SensorNoise", "paper_disturbance",
           "stack_disturbances", "disturbance_table"]


@dataclass(frozen=True)
class NoDisturbance:
    n: int

    def value(self, t):
        return np.zeros(self.n)

    def to_dict(self):
        return {"type": "none"}


@dataclass(frozen=True)
class SinusoidDisturbance:
    """u_d(t) = offset + amplitude · sin(frequency · t + phase) (N·m, rad/s, rad)."""

    signal: Sinusoid

    @classmethod
    def make(cls, amplitude, frequency, phase=0.0, offset=0.0, n=None) -> SinusoidDisturbance:
        return cls(Sinusoid.make(amplitude, frequency, phase, offset, n))

    @property
    def n(self) -> int:
        return self.signal.n

    def value(self, t):
        return self.signal.value(t)

    def scaled(self, factor: float) -> SinusoidDisturbance:
        s = self.signal
        return SinusoidDisturbance(Sinusoid(s.amplitude * factor, s.frequency, s.phase, s.offset * factor))

    def to_dict(self):
        return {"type": "sinusoid", **self.signal.to_dict()}


@dataclass(frozen=True)
class ConstantDisturbance:
    """A constant torque u_d (N·m)."""

    torque: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "torque", as_joint_array("disturbance torque", self.torque))

    @property
    def n(self) -> int:
        return self.torque.shape[-1]

    def value(self, t):
        return self.torque

    def scaled(self, factor: float) -> ConstantDisturbance:
        return ConstantDisturbance(self.torque * factor)

    def to_dict(self):
        return {"type": "constant", "torque": self.torque.tolist()}


class CallableDisturbance:
    """A user function ``fn(t) -> u_d`` of shape (n,), N·m (the python-control convention)."""

    def __init__(self, fn: Callable[[float], Sequence[float]], n: int):
        self.fn, self.n = fn, int(n)
        if np.shape(fn(0.0)) != (self.n,):
            raise DimensionError(f"disturbance function must return shape ({self.n},), got {np.shape(fn(0.0))}")

    def value(self, t):
        return np.asarray(self.fn(t), dtype=float)

    def to_dict(self):
        return {"type": "callable", "repr": repr(self.fn)}


class RandomDisturbance:
    """Seeded Gaussian torque noise, std per joint (N·m), each sample held ``hold`` s."""

    def __init__(self, std, seed: int, hold: float = 1e-3):
        self.std = as_joint_array("disturbance std", std, nonnegative=True)
        self.seed, self.hold = int(seed), float(hold)
        self.n = self.std.shape[-1]
        self._noise = BlockNoise(self.std, self.seed, self.hold)

    def value(self, t):
        return self._noise.value(t)

    def scaled(self, factor: float) -> RandomDisturbance:
        return RandomDisturbance(self.std * factor, self.seed, self.hold)

    def to_dict(self):
        return {"type": "random", "std": self.std.tolist(), "seed": self.seed, "hold": self.hold}


class SumDisturbance:
    """The sum of several disturbances (e.g. the paper's sinusoid plus noise)."""

    def __init__(self, parts: Sequence):
        if not parts:
            raise ParameterError("SumDisturbance needs at least one part")
        self.parts = list(parts)
        self.n = self.parts[0].n

    def value(self, t):
        out = self.parts[0].value(t)
        for p in self.parts[1:]:
            out = out + p.value(t)
        return out

    def scaled(self, factor: float) -> SumDisturbance:
        return SumDisturbance([p.scaled(factor) for p in self.parts])

    def to_dict(self):
        return {"type": "sum", "parts": [p.to_dict() for p in self.parts]}


def paper_disturbance() -> SinusoidDisturbance:
    """u_d(t) = [0.5 cos πt, 0.5 sin πt] N·m (Section 4)."""
    return SinusoidDisturbance.make([0.5, 0.5], np.pi, [np.pi / 2, 0.0])


class _StackedDisturbance:
    def __init__(self, items):
        self.items, self.n = list(items), items[0].n

    def value(self, t):
        return np.stack([np.broadcast_to(d.value(t), (self.n,)) for d in self.items])


class _StackedRandom:
    def __init__(self, items: Sequence[RandomDisturbance]):
        self.n = items[0].n
        self._noise = BlockNoise(np.stack([d.std for d in items]), [d.seed for d in items], items[0].hold)

    def value(self, t):
        return self._noise.value(t)


def stack_disturbances(items: Sequence) -> object:
    """One disturbance evaluating a batch at once, shape (B, n) (or broadcastable)."""
    first = items[0]
    dicts = [d.to_dict() for d in items]
    if all(d is first for d in items) or (dicts[0]["type"] != "callable" and all(x == dicts[0] for x in dicts)):
        return first
    if all(isinstance(d, (SinusoidDisturbance, NoDisturbance)) for d in items):
        n = first.n
        sigs = [d.signal if isinstance(d, SinusoidDisturbance) else Sinusoid.make(0.0, 0.0, 0.0, 0.0, n) for d in items]
        return SinusoidDisturbance(Sinusoid.stack(sigs))
    if all(isinstance(d, RandomDisturbance) for d in items) and len({d.hold for d in items}) == 1:
        return _StackedRandom(items)
    return _StackedDisturbance(items)


def disturbance_table(dist, times) -> np.ndarray:
    """``dist.value(t)`` at every time of ``times`` (K,): shape (K, n) or (K, B, n).

    Row k equals ``dist.value(times[k])`` bit for bit: sinusoids and seeded noise are
    evaluated for all times at once with the same operations, constants are broadcast,
    sums add their parts' tables, anything else is evaluated time by time.  The
    simulator fills these tables ahead of the integration loop.
    """
    times = np.asarray(times, dtype=float)
    K = times.shape[0]
    kind = type(dist)   # exact types: a subclass may redefine value()
    if kind is SinusoidDisturbance:
        return dist.signal.value_table(times)
    if kind in (NoDisturbance, ConstantDisturbance):
        x = np.asarray(dist.value(0.0), dtype=float)
        return np.broadcast_to(x, (K,) + x.shape)
    if kind in (RandomDisturbance, _StackedRandom):
        return dist._noise.table(times)
    if kind is SumDisturbance:
        out = disturbance_table(dist.parts[0], times)
        for p in dist.parts[1:]:
            x = disturbance_table(p, times)
            # Align (K, n) with (K, B, n) as value(t) aligns (n,) with (B, n).
            if x.ndim < out.ndim:
                x = x[:, None]
            elif out.ndim < x.ndim:
                out = out[:, None]
            out = out + x
        return out
    values = [np.asarray(dist.value(float(t)), dtype=float) for t in times]
    shape = np.broadcast_shapes(*(v.shape for v in values))
    return np.stack([np.broadcast_to(v, shape) for v in values])


def is_zero_disturbance(dist) -> bool:
    """True for a disturbance that is identically zero (the simulator skips adding it)."""
    return type(dist) is NoDisturbance


# Sensor noise is part of the sensor stage (dsmc_pin/sensors.py); the old name stays
# importable from here.
from .sensors import SensorNoise  # noqa: E402


class DisturbanceArgs(NamedTuple):
    """The disturbance stage's kernel arguments for one block: u_d at the integrator's
    stage times of every plant step (S, K·m, B, n) and at each period's start (K, B, n), N·m."""

    any: bool                 # a disturbance at all (else u_d = 0)
    at_stage: np.ndarray      # (S, K·m, B, n), or (1, 1, B, n) zeros
    at_period: np.ndarray     # (K, B, n)


def disturbance_args(dist, k0: int, k1: int, period: float, dt: float, m: int, offsets, B: int,
                     n: int) -> DisturbanceArgs:
    """:class:`DisturbanceArgs` of periods [k0, k1) (plant step j of period k at
    (k · m + j) · dt, stage s at that plus ``offsets[s]``)."""
    K = k1 - k0
    if type(dist) is NoDisturbance:
        return DisturbanceArgs(False, np.zeros((1, 1, B, n)), np.zeros((K, B, n)))
    tj = np.arange(k0 * m, k1 * m) * dt

    def batch(x):
        x = np.asarray(x, dtype=float)
        return np.broadcast_to(x[:, None] if x.ndim == 2 else x, (x.shape[0], B, x.shape[-1]))
    stages = np.ascontiguousarray(np.stack([batch(disturbance_table(dist, tj if off == 0.0 else tj + off))
                                            for off in offsets]))
    at_k = stages[0][::m] if offsets[0] == 0.0 else batch(disturbance_table(dist, np.arange(k0, k1) * period))
    return DisturbanceArgs(True, stages, np.ascontiguousarray(at_k))
