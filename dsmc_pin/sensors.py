"""The sensor stage: what the controller measures of the true joint state.

Per joint, composable, in this order (each part optional)::

    q_m[k] = Δ · round((q(kT) + n_q[k]) / Δ) + b_q          encoder: noise, quantisation, bias
    v_m[k] = v(kT) + n_v[k] + b_v                           "measured" velocity (tachometer)
       or  v_m[k] = α v_m[k−1] + (1 − α)(q_m[k] − q_m[k−1]) / T     "differentiated"
    controller input at period k: (q_m, v_m)[k − L]         latency of L whole periods

with Δ = 2π / counts_per_rev, n_q, n_v zero-mean white Gaussian (std ``q_std``,
``v_std``), α = exp(−ω_v T) (a first-order low-pass of bandwidth ω_v rad/s on the
backward difference, the "filtered differentiation" a drive does), and T the control
period.  Before L periods have passed the controller sees the first measurement.

Noise is seeded per scenario: sample k of a scenario is a function of (seed, k) only,
so a scenario gives the same numbers alone and inside any batch.  The plant is not
affected by the sensor stage; the controller sees only what it outputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .errors import DimensionError, ParameterError
from .signals import BlockNoise, as_joint_array

__all__ = ["Sensors", "SensorBank", "SensorState", "SensorNoise", "VELOCITY_MODES"]

VELOCITY_MODES = ("measured", "differentiated")


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


@dataclass(frozen=True)
class Sensors:
    """A per-joint measurement model (see the module doc); scalars apply to every joint.

    counts_per_rev : encoder counts per revolution (> 0 integer), or None (no quantisation).
    q_std, v_std : white-noise standard deviations, rad and rad/s (>= 0).
    q_bias, v_bias : constant offsets, rad and rad/s.
    latency : whole control periods between sampling and the controller (>= 0 integer).
    velocity : ``"measured"`` (true q̇ + noise + bias) or ``"differentiated"``
        (filtered backward difference of the measured positions; v_std, v_bias unused).
    velocity_bandwidth : ω_v of that filter, rad/s (> 0; inf = raw backward difference).
    seed : seeds the noise (integer >= 0).
    """

    counts_per_rev: int | Sequence[int] | None = None
    q_std: float | Sequence[float] = 0.0
    v_std: float | Sequence[float] = 0.0
    q_bias: float | Sequence[float] = 0.0
    v_bias: float | Sequence[float] = 0.0
    latency: int = 0
    velocity: str = "measured"
    velocity_bandwidth: float = 200.0
    seed: int = 0

    def __post_init__(self):
        for name in ("q_std", "v_std", "q_bias", "v_bias"):
            raw = getattr(self, name)
            try:
                arr = as_joint_array(f"sensors.{name}", raw, nonnegative=name.endswith("std"))
            except (TypeError, ValueError) as exc:
                if isinstance(exc, ParameterError):
                    raise
                raise ParameterError(f"sensors.{name} must be a number or one number per joint, got {raw!r}") from None
            if arr.ndim > 1:
                raise ParameterError(f"sensors.{name} must be a number or one number per joint, got shape {arr.shape}")
            object.__setattr__(self, name, arr)
        c = self.counts_per_rev
        if c is not None:
            vals = np.atleast_1d(np.asarray(c, dtype=object))
            if not all(_is_int(x) or (isinstance(x, float) and x.is_integer()) for x in vals) \
                    or np.any(np.asarray(vals, dtype=float) <= 0):
                raise ParameterError(f"sensors.counts_per_rev must be a positive integer (or one per joint), "
                                     f"got {c!r}")
            object.__setattr__(self, "counts_per_rev", np.asarray(c, dtype=float))
        if not _is_int(self.latency) or self.latency < 0:
            raise ParameterError(f"sensors.latency must be a whole number of control periods >= 0, "
                                 f"got {self.latency!r}")
        if self.velocity not in VELOCITY_MODES:
            raise ParameterError(f"sensors.velocity must be one of {list(VELOCITY_MODES)}, got {self.velocity!r}")
        bw = self.velocity_bandwidth
        if isinstance(bw, bool) or not isinstance(bw, (int, float, np.number)) or not bw > 0:
            raise ParameterError(f"sensors.velocity_bandwidth must be > 0 rad/s (inf: no filter), got {bw!r}")
        if not _is_int(self.seed) or self.seed < 0:
            raise ParameterError(f"sensors.seed must be an integer >= 0, got {self.seed!r}")

    @property
    def n(self) -> int | None:
        """Joints this model is sized for (None: scalars only, any arm)."""
        sizes = {np.shape(getattr(self, k))[-1] for k in ("q_std", "v_std", "q_bias", "v_bias")
                 if np.ndim(getattr(self, k))}
        if self.counts_per_rev is not None and np.ndim(self.counts_per_rev):
            sizes.add(np.shape(self.counts_per_rev)[-1])
        if len(sizes) > 1:
            raise DimensionError(f"sensor parameters have different lengths {sorted(sizes)}")
        return sizes.pop() if sizes else None

    @property
    def ideal(self) -> bool:
        """True when the stage passes q, q̇ through unchanged."""
        return (self.counts_per_rev is None and self.latency == 0 and self.velocity == "measured"
                and not np.any(self.q_std) and not np.any(self.v_std)
                and not np.any(self.q_bias) and not np.any(self.v_bias))

    def to_dict(self) -> dict:
        out = {}
        for k in ("counts_per_rev", "q_std", "v_std", "q_bias", "v_bias"):
            v = getattr(self, k)
            if v is not None:
                out[k] = np.asarray(v).tolist()
        out.update(latency=self.latency, velocity=self.velocity,
                   velocity_bandwidth=float(self.velocity_bandwidth), seed=self.seed)
        return out


def SensorNoise(q_std, v_std, seed: int) -> Sensors:
    """White noise on the measured q (rad) and q̇ (rad/s): ``Sensors(q_std=, v_std=, seed=)``."""
    return Sensors(q_std=q_std, v_std=v_std, seed=seed)


class SensorState(NamedTuple):
    """The stage's memory: the last measured positions and velocity, and the delay line."""

    q_prev: np.ndarray        # (B, n) last quantised position, rad
    v_filt: np.ndarray        # (B, n) last differentiated velocity, rad/s
    line_q: np.ndarray        # (L + 1, B, n) measurements of the last L + 1 periods
    line_v: np.ndarray
    k: int                    # periods measured so far


class SensorBank:
    """The sensor models of B scenarios (None = ideal), evaluated on (B, n) arrays."""

    def __init__(self, models: Sequence[Sensors | None], n: int, period: float):
        self.B, self.n, self.T = len(models), n, float(period)
        for m in models:
            if m is not None and m.n not in (None, n):
                raise DimensionError(f"sensor model has {m.n} joints, the arm has {n}")
        self.ideal = all(m is None or m.ideal for m in models)
        ms = [m if m is not None else Sensors() for m in models]

        def joint(name):
            return np.stack([np.broadcast_to(np.asarray(getattr(m, name), dtype=float), (n,)) for m in ms])

        self.q_std, self.v_std, self.q_bias, self.v_bias = (joint(k) for k in ("q_std", "v_std", "q_bias", "v_bias"))
        counts = np.stack([np.broadcast_to(np.inf if m.counts_per_rev is None else m.counts_per_rev, (n,))
                           for m in ms]).astype(float)
        self.quantised = bool(np.isfinite(counts).any())
        self.step = np.where(np.isfinite(counts), 2.0 * np.pi / counts, 0.0)      # Δ, rad (0: none)
        self.diff = np.array([m.velocity == "differentiated" for m in ms])[:, None]
        self.any_diff = bool(self.diff.any())
        self.alpha = np.array([np.exp(-m.velocity_bandwidth * self.T) for m in ms])[:, None]
        self.latency = np.array([m.latency for m in ms], dtype=np.intp)
        self.L = int(self.latency.max(initial=0))
        self.noisy = bool(self.q_std.any() or self.v_std.any())
        self._noise = BlockNoise(np.concatenate([self.q_std, self.v_std], axis=1),
                                 [m.seed for m in ms], self.T) if self.noisy else None

    def noise_table(self, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray] | None:
        """White noise (n_q, n_v) of periods [k0, k1), each (K, B, n); None without noise."""
        if self._noise is None:
            return None
        x = self._noise.table(np.arange(k0, k1) * self.T)
        if x.ndim == 2:
            x = x[:, None]
        return x[..., :self.n], x[..., self.n:]

    def _sample(self, q, v, nq, nv):
        qm = q if nq is None else q + nq
        if self.quantised:
            qm = np.where(self.step > 0, self.step * np.round(qm / np.where(self.step > 0, self.step, 1.0)), qm)
        qm = qm + self.q_bias
        vm = (v if nv is None else v + nv) + self.v_bias
        return qm, vm

    def initial_state(self, q0: np.ndarray, v0: np.ndarray, noise=None) -> tuple[SensorState, np.ndarray, np.ndarray]:
        """The state after the first measurement (period 0), and that measurement."""
        nq, nv = (None, None) if noise is None else noise
        qm, vm = self._sample(q0, v0, nq, nv)
        if self.any_diff:
            vm = np.where(self.diff, v0, vm)       # the drive's filter starts at the true velocity
        line_q = np.broadcast_to(qm, (self.L + 1,) + qm.shape).copy()
        line_v = np.broadcast_to(vm, (self.L + 1,) + vm.shape).copy()
        return SensorState(qm, vm, line_q, line_v, 1), qm, vm

    def measure(self, state: SensorState, q: np.ndarray, v: np.ndarray, noise=None):
        """One period: true (q, q̇) (B, n) -> (measured q, measured q̇, new state)."""
        nq, nv = (None, None) if noise is None else noise
        qm, vm = self._sample(q, v, nq, nv)
        v_filt = state.v_filt
        if self.any_diff:
            v_diff = self.alpha * state.v_filt + (1.0 - self.alpha) * (qm - state.q_prev) / self.T
            vm = np.where(self.diff, v_diff, vm)
            v_filt = vm
        if self.L == 0:
            return qm, vm, SensorState(qm, v_filt, state.line_q, state.line_v, state.k + 1)
        slot = state.k % (self.L + 1)
        line_q, line_v = state.line_q.copy(), state.line_v.copy()
        line_q[slot], line_v[slot] = qm, vm
        # Scenario b reads the slot of period k − L_b (the first sample before that).
        read = np.maximum(state.k - self.latency, 0) % (self.L + 1)
        cols = np.arange(self.B)
        return (line_q[read, cols], line_v[read, cols],
                SensorState(qm, v_filt, line_q, line_v, state.k + 1))
