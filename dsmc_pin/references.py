"""Desired joint trajectories q_d(t) with their first two derivatives.

A reference is any object with ``sample(t) -> (q_d, q̇_d, q̈_d)``, arrays of shape
(n,) or, for a batch, (B, n).  The paper's Section 4 reference is
:func:`paper_reference`: q_d = [cos πt, sin πt].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from .errors import DimensionError
from .signals import Sinusoid, as_joint_array

__all__ = ["Reference", "SinusoidReference", "ConstantReference", "CallableReference",
           "paper_reference", "stack_references", "reference_table"]


class Reference(Protocol):
    n: int

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class SinusoidReference:
    """q_d(t) = offset + amplitude · sin(frequency · t + phase), per joint (rad, rad/s)."""

    signal: Sinusoid

    @classmethod
    def make(cls, amplitude, frequency, phase=0.0, offset=0.0, n=None) -> SinusoidReference:
        return cls(Sinusoid.make(amplitude, frequency, phase, offset, n))

    @property
    def n(self) -> int:
        return self.signal.n

    def sample(self, t):
        return self.signal.derivatives(t)

    def to_dict(self) -> dict:
        return {"type": "sinusoid", **self.signal.to_dict()}


@dataclass(frozen=True)
class ConstantReference:
    """A set point q_d (rad)."""

    q: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "q", as_joint_array("reference q", self.q))

    @property
    def n(self) -> int:
        return self.q.shape[-1]

    def sample(self, t):
        z = np.zeros_like(self.q)
        return self.q, z, z

    def to_dict(self) -> dict:
        return {"type": "constant", "q": self.q.tolist()}


class CallableReference:
    """A user function ``fn(t) -> (q_d, q̇_d, q̈_d)``, each of shape (n,)."""

    def __init__(self, fn: Callable[[float], tuple], n: int):
        self.fn, self.n = fn, int(n)
        out = fn(0.0)
        if len(out) != 3 or any(np.shape(x) != (self.n,) for x in out):
            raise DimensionError(f"reference function must return (q_d, dq_d, ddq_d) of shape ({self.n},) each")

    def sample(self, t):
        return tuple(np.asarray(x, dtype=float) for x in self.fn(t))

    def to_dict(self) -> dict:
        return {"type": "callable", "repr": repr(self.fn)}


def paper_reference() -> SinusoidReference:
    """q_d = [cos πt, sin πt] (Section 4)."""
    return SinusoidReference.make([1.0, 1.0], np.pi, [np.pi / 2, 0.0])


class _StackedReference:
    def __init__(self, refs: Sequence):
        self.refs = list(refs)
        self.n = self.refs[0].n

    def sample(self, t):
        parts = [r.sample(t) for r in self.refs]
        return tuple(np.stack([np.broadcast_to(p[i], (self.n,)) for p in parts]) for i in range(3))


def stack_references(refs: Sequence) -> object:
    """One reference that samples a batch of references at once, shape (B, n).

    Identical references are evaluated once (broadcast); sinusoids are vectorised;
    anything else is sampled one by one.
    """
    first = refs[0]
    if all(r is first for r in refs) or (
            hasattr(first, "to_dict") and first.to_dict().get("type") != "callable"
            and all(hasattr(r, "to_dict") and r.to_dict() == first.to_dict() for r in refs)):
        return first
    if all(isinstance(r, SinusoidReference) for r in refs):
        return SinusoidReference(Sinusoid.stack([r.signal for r in refs]))
    return _StackedReference(refs)


def reference_table(ref, times) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q_d, q̇_d, q̈_d) of ``ref`` at every time of ``times`` (K,), each (K, n) or (K, B, n).

    Row k equals ``ref.sample(times[k])`` bit for bit: sinusoids are evaluated for all
    times at once with the same operations, constants are broadcast, anything else is
    sampled time by time.  The simulator fills these tables ahead of the control loop.
    """
    times = np.asarray(times, dtype=float)
    if type(ref) is SinusoidReference:       # exact types: a subclass may redefine sample()
        return ref.signal.derivatives_table(times)
    if type(ref) is ConstantReference:
        q, v, a = ref.sample(0.0)
        K = times.shape[0]
        return (np.broadcast_to(q, (K,) + q.shape), np.broadcast_to(v, (K,) + v.shape),
                np.broadcast_to(a, (K,) + a.shape))
    samples = [ref.sample(float(t)) for t in times]
    shape = np.broadcast_shapes(*(np.shape(x) for smp in samples for x in smp))
    qs, vs, acs = (np.stack([np.broadcast_to(np.asarray(smp[i], dtype=float), shape) for smp in samples])
                   for i in range(3))
    return qs, vs, acs


class ReferenceArgs(NamedTuple):
    """The reference stage's kernel arguments for one block of periods: (q_d, q̇_d, q̈_d)
    at t = k · T for the block's periods, each (K, B, n) (rad, rad/s, rad/s²)."""

    q: np.ndarray
    v: np.ndarray
    a: np.ndarray


def reference_args(ref, k0: int, k1: int, period: float, B: int) -> ReferenceArgs:
    """:class:`ReferenceArgs` of periods [k0, k1) (t = k · period, as the loop's clock)."""
    tk = np.arange(k0, k1) * period
    out = []
    for x in reference_table(ref, tk):
        x = np.asarray(x, dtype=float)
        out.append(np.ascontiguousarray(np.broadcast_to(x[:, None] if x.ndim == 2 else x, (k1 - k0, B, x.shape[-1]))))
    return ReferenceArgs(*out)
