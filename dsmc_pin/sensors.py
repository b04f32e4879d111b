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

The noise is tabulated for a block of periods ahead (:meth:`SensorBank.noise_table`);
each period's arithmetic (noise and bias, quantisation, differentiation, delay line) is
one compiled kernel call on (B, n) arrays (:func:`sensor_measure`, and
:func:`sensor_start` for period 0), the one implementation of these rules.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .errors import DimensionError, ParameterError
from .jit import kernel
from .signals import BlockNoise, as_joint_array

__all__ = ["Sensors", "SensorBank", "SensorState", "SensorNoise", "VELOCITY_MODES", "encoder_position",
           "sensor_start", "sensor_measure"]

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
    """The stage's memory: the delay line of the last L + 1 measurements and the period count.

    ``line[k % (L + 1)]`` holds the undelayed measurement of period k: ``[0]`` the
    quantised position (rad), ``[1]`` the velocity (rad/s; for a differentiated
    velocity, the filter's output).  Never modified once returned: each period makes a
    new state.
    """

    line: np.ndarray          # (L + 1, 2, B, n)
    k: int                    # periods measured so far

    @property
    def q_prev(self) -> np.ndarray:
        """(B, n) the last period's quantised position, rad."""
        return self.line[(self.k - 1) % self.line.shape[0], 0]

    @property
    def v_filt(self) -> np.ndarray:
        """(B, n) the last period's measured velocity, rad/s."""
        return self.line[(self.k - 1) % self.line.shape[0], 1]


# ---------------------------------------------------------------------------- the kernels
@kernel
def encoder_position(q, n_q, step, bias):
    """One joint's measured angle, rad: Δ · round((q + n_q) / Δ) + b_q (Δ = ``step``;
    Δ = 0: no quantisation).  Rounding is half to even (``numpy.rint``)."""
    x = q + n_q
    if step > 0.0:
        x = step * np.rint(x / step)
    return x + bias


@kernel
def sensor_start(q, v, n_q, n_v, joint, diff, lines):
    """The first measurement (period 0) of true states (B, n) and its noise (B, n),
    written into every slot of a new delay line (``lines`` = L + 1 slots; see
    :class:`SensorState`).  ``joint`` (3, B, n): encoder step Δ (0: none), q bias, v bias;
    ``diff`` (B,) bool: differentiated velocity, which starts at the true q̇ (the drive's
    filter starts settled).
    """
    B, n = q.shape
    line = np.empty((lines, 2, B, n))
    for b in range(B):
        for i in range(n):
            x = encoder_position(q[b, i], n_q[b, i], joint[0, b, i], joint[1, b, i])
            y = v[b, i] if diff[b] else (v[b, i] + n_v[b, i]) + joint[2, b, i]
            for s in range(lines):
                line[s, 0, b, i] = x
                line[s, 1, b, i] = y
    return line


@kernel
def sensor_measure(q, v, n_q, n_v, joint, diff, alpha, latency, period, line, k):
    """Period k >= 1 of the sensor stage on (B, n) arrays (see the module doc).

    q, v : true state (B, n); n_q, n_v : this period's noise (B, n; zeros for none);
    joint : (3, B, n) encoder step Δ (0: none), q bias, v bias; diff : (B,) bool,
    differentiated velocity; alpha : (B,) its filter pole e^{−ω_v T}; latency : (B,)
    whole periods L_b; period : T, s; line : (L + 1, 2, B, n) the delay line after
    period k − 1 (:class:`SensorState`, not modified).

    Returns ``(seen, line)``: ``seen`` (2, B, n) the measured q and q̇ the controller sees
    (those of period k − L_b; before that, of period 0), and the new delay line.
    """
    B, n = q.shape
    lines = line.shape[0]
    new = line.copy()
    seen = np.empty((2, B, n))
    slot = k % lines
    prev = (k - 1) % lines
    for b in range(B):
        read = max(k - latency[b], 0) % lines
        a = alpha[b]
        for i in range(n):
            x = encoder_position(q[b, i], n_q[b, i], joint[0, b, i], joint[1, b, i])
            if diff[b]:       # filtered backward difference of the measured positions
                y = a * line[prev, 1, b, i] + (1.0 - a) * (x - line[prev, 0, b, i]) / period
            else:
                y = (v[b, i] + n_v[b, i]) + joint[2, b, i]
            new[slot, 0, b, i] = x
            new[slot, 1, b, i] = y
            seen[0, b, i] = new[read, 0, b, i]
            seen[1, b, i] = new[read, 1, b, i]
    return seen, new


class SensorBank:
    """The sensor models of B scenarios (None = ideal), evaluated on (B, n) arrays.

    Each call is one compiled kernel (:func:`sensor_start`, :func:`sensor_measure`);
    the noise is tabulated per block of periods ahead (:meth:`noise_table`).
    """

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
        step = np.where(np.isfinite(counts), 2.0 * np.pi / counts, 0.0)           # Δ, rad (0: none)
        # the kernels' per-joint parameters, (3, B, n): Δ, q bias, v bias
        self._joint = np.stack([step, self.q_bias, self.v_bias])
        self.step = self._joint[0]
        self.diff = np.array([m.velocity == "differentiated" for m in ms], dtype=np.bool_)
        self.any_diff = bool(self.diff.any())
        self.alpha = np.array([np.exp(-m.velocity_bandwidth * self.T) for m in ms], dtype=float)
        self.latency = np.array([m.latency for m in ms], dtype=np.int64)
        self.L = int(self.latency.max(initial=0))
        self.noisy = bool(self.q_std.any() or self.v_std.any())
        self._noise = BlockNoise(np.concatenate([self.q_std, self.v_std], axis=1),
                                 [m.seed for m in ms], self.T) if self.noisy else None
        self._silent = np.zeros((self.B, n))       # the noise of a noiseless stage (never written)

    def noise_table(self, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray] | None:
        """White noise (n_q, n_v) of periods [k0, k1), each (K, B, n); None without noise."""
        if self._noise is None:
            return None
        x = self._noise.table(np.arange(k0, k1) * self.T)
        if x.ndim == 2:
            x = x[:, None]
        return x[..., :self.n], x[..., self.n:]

    def initial_state(self, q0: np.ndarray, v0: np.ndarray, noise=None) -> tuple[SensorState, np.ndarray, np.ndarray]:
        """The state after the first measurement (period 0), and that measurement."""
        nq, nv = (self._silent, self._silent) if noise is None else noise
        line = sensor_start(np.asarray(q0, dtype=float), np.asarray(v0, dtype=float), nq, nv,
                            self._joint, self.diff, self.L + 1)
        return SensorState(line, 1), line[0, 0], line[0, 1]

    def measure(self, state: SensorState, q: np.ndarray, v: np.ndarray, noise=None):
        """One period: true (q, q̇) (B, n) -> (measured q, measured q̇, new state)."""
        nq, nv = (self._silent, self._silent) if noise is None else noise
        seen, line = sensor_measure(q, v, nq, nv, self._joint, self.diff, self.alpha, self.latency, self.T,
                                    state.line, state.k)
        return seen[0], seen[1], SensorState(line, state.k + 1)
