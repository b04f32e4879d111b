"""Time signals shared by references and disturbances: sinusoids and seeded noise.

Every signal is a pure function of time, vectorised over a leading batch axis: a
signal built from per-scenario parameters of shape (B, n) returns (B, n) arrays, one
built from (n,) parameters returns (n,) arrays that broadcast.  Seeded noise is a pure
function of (seed, sample index), so the same scenario gives the same numbers however
it is batched and in whatever order its samples are asked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import DimensionError, ParameterError

__all__ = ["Sinusoid", "BlockNoise", "as_joint_array"]


def as_joint_array(name: str, value, n: int | None = None, *, positive=False, nonnegative=False) -> np.ndarray:
    """``value`` as a float array of shape (n,) (scalars broadcast), validated."""
    arr = np.asarray(value, dtype=float)
    if n is not None:
        if arr.ndim == 0:
            arr = np.full(n, float(arr))
        elif arr.shape[-1:] != (n,):
            raise DimensionError(f"{name} must be a scalar or have {n} entries (one per joint), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ParameterError(f"{name} must be finite, got {arr.tolist()}")
    if positive and np.any(arr <= 0):
        raise ParameterError(f"{name} must be > 0, got {arr.tolist()}")
    if nonnegative and np.any(arr < 0):
        raise ParameterError(f"{name} must be >= 0, got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class Sinusoid:
    """x(t) = offset + amplitude · sin(frequency · t + phase), per joint.

    amplitude, offset in the signal's unit (rad, N·m); frequency in rad/s; phase in rad.
    The paper's reference q_d = [cos πt, sin πt] is ``Sinusoid([1, 1], π, [π/2, 0])``.
    """

    amplitude: np.ndarray
    frequency: np.ndarray
    phase: np.ndarray
    offset: np.ndarray

    @classmethod
    def make(cls, amplitude, frequency, phase=0.0, offset=0.0, n: int | None = None) -> Sinusoid:
        a = np.asarray(amplitude, dtype=float)
        n = n if n is not None else (a.shape[-1] if a.ndim else None)
        if n is None:
            raise DimensionError("Sinusoid needs per-joint amplitudes or an explicit n")
        return cls(as_joint_array("amplitude", amplitude, n), as_joint_array("frequency", frequency, n),
                   as_joint_array("phase", phase, n), as_joint_array("offset", offset, n))

    @property
    def n(self) -> int:
        return self.amplitude.shape[-1]

    def value(self, t: float) -> np.ndarray:
        return self.offset + self.amplitude * np.sin(self.frequency * t + self.phase)

    def derivatives(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, ẋ, ẍ) at time t."""
        arg = self.frequency * t + self.phase
        s, c = np.sin(arg), np.cos(arg)
        w = self.frequency
        return self.offset + self.amplitude * s, self.amplitude * w * c, -self.amplitude * w * w * s

    def _times(self, times) -> np.ndarray:
        # A leading time axis in front of the parameters' own (n,) or (B, n) shape.
        return np.asarray(times, dtype=float).reshape((-1,) + (1,) * self.amplitude.ndim)

    def value_table(self, times) -> np.ndarray:
        """:meth:`value` at every time of ``times`` (K,): shape (K, n) or (K, B, n).

        The same floating-point operations as :meth:`value`, element by element, so
        row k equals ``value(times[k])`` bit for bit.
        """
        t = self._times(times)
        return self.offset + self.amplitude * np.sin(self.frequency * t + self.phase)

    def derivatives_table(self, times) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`derivatives` at every time of ``times`` (K,), each (K, n) or (K, B, n)."""
        arg = self.frequency * self._times(times) + self.phase
        s, c = np.sin(arg), np.cos(arg)
        w = self.frequency
        return self.offset + self.amplitude * s, self.amplitude * w * c, -self.amplitude * w * w * s

    @staticmethod
    def stack(items: list[Sinusoid]) -> Sinusoid:
        """One signal evaluating all ``items`` at once, shape (B, n)."""
        return Sinusoid(*(np.stack([getattr(s, f) for s in items])
                          for f in ("amplitude", "frequency", "phase", "offset")))

    def to_dict(self) -> dict:
        return {k: np.asarray(getattr(self, k)).tolist() for k in ("amplitude", "frequency", "phase", "offset")}


class BlockNoise:
    """Zero-mean Gaussian samples, held for ``hold`` seconds, from per-scenario seeds.

    Sample i of a scenario with seed s is a function of (s, i) only: samples come in
    blocks of :attr:`BLOCK` drawn from ``numpy.random.default_rng([s, block])``.

    Parameters
    ----------
    std : array (n,) or (B, n), standard deviation per joint (>= 0)
    seeds : sequence of int, one per scenario (length B), or one int
    hold : float, seconds each sample is held (> 0)
    """

    BLOCK = 1024

    def __init__(self, std, seeds, hold: float):
        self.std = np.asarray(std, dtype=float)
        self.single = np.ndim(seeds) == 0
        self.seeds = [int(seeds)] if self.single else [int(s) for s in seeds]
        if not (np.isfinite(hold) and hold > 0):
            raise ParameterError(f"noise hold time must be finite and > 0, got {hold!r}")
        self.hold = float(hold)
        self.n = self.std.shape[-1]
        self._block = -1
        self._data: np.ndarray | None = None   # the block of samples last drawn (BLOCK of them)

    def _index(self, t: float) -> int:
        # t is k * dt; the small margin keeps k*dt/hold from rounding just below an integer.
        return int(np.floor(t / self.hold + 1e-9))

    def value(self, t: float) -> np.ndarray:
        i = self._index(t)
        b, j = divmod(i, self.BLOCK)
        if b != self._block:
            self._data = np.stack([np.random.default_rng([s, b]).standard_normal((self.BLOCK, self.n))
                                   for s in self.seeds])
            self._block = b
        assert self._data is not None
        out = self._data[:, j, :] * self.std
        return out[0] if self.single else out

    def table(self, times) -> np.ndarray:
        """:meth:`value` at every time of ``times`` (K,): shape (K, n) or (K, B, n), bit for bit."""
        times = np.asarray(times, dtype=float)
        idx = np.floor(times / self.hold + 1e-9).astype(np.int64)
        blocks, j = np.divmod(idx, self.BLOCK)
        S = len(self.seeds)
        raw = np.empty((times.shape[0], S, self.n))
        for b in np.unique(blocks):
            sel = blocks == b
            if b == self._block and self._data is not None:
                data = self._data
            else:
                data = np.stack([np.random.default_rng([s, int(b)]).standard_normal((self.BLOCK, self.n))
                                 for s in self.seeds])
            raw[sel] = data[:, j[sel], :].transpose(1, 0, 2)
        out = raw * self.std
        return out[:, 0] if self.single else out
