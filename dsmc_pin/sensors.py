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
one compiled row kernel (:func:`measure_row`, scenario b of the batch, period k; period
0 fills the delay line), the one implementation of these rules.

What a control engineer reads off these sensors' datasheets, and what a controller is
told (:class:`Hardware`, :meth:`Sensors.hardware`), is worked out here too: the
position noise √(σ_q² + Δ²/12) of a noisy encoder of step Δ (the variance of a uniform
quantisation error is Δ²/12), and whether the velocity is measured or differentiated.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import bus as S
from .errors import DimensionError, ParameterError
from .jit import kernel
from .signals import BlockNoise, as_joint_array

__all__ = ["Sensors", "SensorBank", "SensorState", "SensorArgs", "SensorNoise", "Hardware", "VELOCITY_MODES",
           "encoder_position", "measure_row"]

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

    def hardware(self, n: int) -> Hardware:
        """What the datasheets say of these sensors on n joints (see :class:`Hardware`)."""
        step2 = 0.0 if self.counts_per_rev is None else (2.0 * np.pi / np.asarray(self.counts_per_rev)) ** 2
        q_noise = np.broadcast_to(np.sqrt(np.asarray(self.q_std) ** 2 + step2 / 12.0), (n,)).astype(float)
        step = np.zeros(n) if self.counts_per_rev is None else \
            np.broadcast_to(2.0 * np.pi / np.asarray(self.counts_per_rev, dtype=float), (n,)).astype(float)
        return Hardware(ideal=self.ideal, q_noise=q_noise, v_std=np.broadcast_to(np.asarray(self.v_std, dtype=float),
                                                                                   (n,)).astype(float),
                        differentiated=self.velocity == "differentiated", resolution=step, latency=int(self.latency))

    def to_dict(self) -> dict:
        out = {}
        for k in ("counts_per_rev", "q_std", "v_std", "q_bias", "v_bias"):
            v = getattr(self, k)
            if v is not None:
                out[k] = np.asarray(v).tolist()
        out.update(latency=self.latency, velocity=self.velocity,
                   velocity_bandwidth=float(self.velocity_bandwidth), seed=self.seed)
        return out


class Hardware(NamedTuple):
    """What a controller is told about the hardware it runs on (the datasheets), never
    about faults or the disturbance: one object, handed to
    :meth:`~dsmc_pin.controllers.base.Controller.informed`.

    ideal : the sensors pass the true state through (nothing below matters then).
    q_noise : (n,) standard deviation of a measured angle, rad: √(σ_q² + Δ²/12).
    v_std : (n,) white noise of a measured velocity, rad/s.
    differentiated : the velocity is differentiated from the positions in the drive
        (not measured; its noise is then the positions' through the filter).
    resolution : (n,) encoder step Δ, rad (0: not quantised).
    latency : whole control periods between sampling and the controller.
    u_max : (n,) the actuators' torque limits, N·m (inf: none).
    """

    ideal: bool = True
    q_noise: np.ndarray | None = None
    v_std: np.ndarray | None = None
    differentiated: bool = False
    resolution: np.ndarray | None = None
    latency: int = 0
    u_max: np.ndarray | None = None

    def key(self) -> tuple:
        """The hardware as a hashable tuple (:meth:`from_key` rebuilds it)."""
        arr = lambda x: None if x is None else tuple(np.asarray(x, dtype=float).tolist())  # noqa: E731
        return (self.ideal, arr(self.q_noise), arr(self.v_std), self.differentiated, arr(self.resolution),
                self.latency, arr(self.u_max))

    @classmethod
    def from_key(cls, key: tuple) -> Hardware:
        arr = lambda x: None if x is None else np.array(x, dtype=float)  # noqa: E731
        ideal, q, v, diff, res, lat, u = key
        return cls(ideal, arr(q), arr(v), diff, arr(res), lat, arr(u))

    @classmethod
    def of(cls, sensors: Sensors | None, limit, n: int) -> Hardware:
        """The hardware of a scenario: its sensors (None: ideal) and its actuators' limits
        (N·m, (n,) or None: unlimited)."""
        hw = cls() if sensors is None else sensors.hardware(n)
        u_max = np.full(n, np.inf) if limit is None else np.broadcast_to(np.asarray(limit, dtype=float), (n,))
        return hw._replace(u_max=np.array(u_max, dtype=float))


def SensorNoise(q_std, v_std, seed: int) -> Sensors:
    """White noise on the measured q (rad) and q̇ (rad/s): ``Sensors(q_std=, v_std=, seed=)``."""
    return Sensors(q_std=q_std, v_std=v_std, seed=seed)



class SensorState(NamedTuple):
    """The stage's memory: the delay line of the last L + 1 measurements and the period count.

    ``line[k % (L + 1)]`` holds the undelayed measurement of period k: ``[0]`` the
    quantised position (rad), ``[1]`` the velocity (rad/s; for a differentiated
    velocity, the filter's output).  (What :meth:`SensorBank.initial_state` and
    :meth:`SensorBank.measure` return; the loop keeps the line in :class:`SensorArgs`.)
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


class SensorArgs(NamedTuple):
    """The sensor stage's kernel arguments for one block of periods (see :class:`SensorBank`)."""

    ideal: bool
    joint: np.ndarray         # (3, B, n) encoder step Δ (0: none), q bias, v bias
    diff: np.ndarray          # (B,) bool: differentiated velocity
    alpha: np.ndarray         # (B,) its filter pole e^{−ω_v T}
    latency: np.ndarray       # (B,) int64 whole periods
    T: float                  # control period, s
    line: np.ndarray          # (L + 1, 2, B, n) the delay line (state, written in place)
    noisy: bool
    noise_q: np.ndarray       # (K, B, n) white noise of the block's periods (zeros (1, B, n) if none)
    noise_v: np.ndarray
    wrap: np.ndarray          # (n,) bool: continuous joints (their angle is handed over within π of q_d)
    faulty: bool              # sensor faults in the run (the tables below are the block's, else (1, B, n))
    q_off: np.ndarray         # (K, B, n) encoder offsets, rad
    q_hold: np.ndarray        # (K, B, n) bool: encoder output held
    q_std: np.ndarray         # (K, B, n) extra encoder noise, rad ...
    z: np.ndarray             # (K, B, n) ... times these standard normal draws
    v_off: np.ndarray         # (K, B, n) velocity-sensor offsets, rad/s
    v_hold: np.ndarray        # (K, B, n) bool: velocity reading held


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
def measure_row(b, k, kk, A, bus):
    """Period k of the sensor stage for scenario b (row kk of the block's tables): the
    true (q, q̇) of ``bus`` rows Q, V -> rows QM, VM, what the controller sees (module doc).

    Period 0 fills the delay line with the first measurement (a differentiated velocity
    starts at the true q̇: the drive's filter starts settled); before L periods have
    passed the controller sees it.  Continuous joints (``A.wrap``) are handed over as
    the angle within π of q_d (bus row QD): the controller's error is an angle difference.
    """
    n = bus.shape[2]
    if A.ideal:
        for i in range(n):
            bus[S.QM, b, i], bus[S.VM, b, i] = bus[S.Q, b, i], bus[S.V, b, i]
    else:
        line = A.line
        lines = line.shape[0]
        row = kk if A.noisy else 0
        rf = kk if A.faulty else 0
        slot = k % lines
        prev = (k - 1) % lines
        read = max(k - A.latency[b], 0) % lines
        a = A.alpha[b]
        for i in range(n):
            nq = A.noise_q[row, b, i]
            if A.faulty:
                nq = nq + A.q_std[rf, b, i] * A.z[rf, b, i]
            x = encoder_position(bus[S.Q, b, i], nq, A.joint[0, b, i], A.joint[1, b, i])
            if A.faulty:
                x = line[prev, 0, b, i] if (k > 0 and A.q_hold[rf, b, i]) else x + A.q_off[rf, b, i]
            if k == 0:
                y = bus[S.V, b, i] if A.diff[b] else (bus[S.V, b, i] + A.noise_v[row, b, i]) + A.joint[2, b, i]
                if A.faulty and not A.diff[b]:
                    y = y + A.v_off[rf, b, i]
                for s in range(lines):
                    line[s, 0, b, i], line[s, 1, b, i] = x, y
            else:
                if A.diff[b]:       # filtered backward difference of the measured positions
                    y = a * line[prev, 1, b, i] + (1.0 - a) * (x - line[prev, 0, b, i]) / A.T
                else:
                    y = (bus[S.V, b, i] + A.noise_v[row, b, i]) + A.joint[2, b, i]
                    if A.faulty:
                        y = line[prev, 1, b, i] if A.v_hold[rf, b, i] else y + A.v_off[rf, b, i]
                line[slot, 0, b, i], line[slot, 1, b, i] = x, y
            bus[S.QM, b, i], bus[S.VM, b, i] = line[read, 0, b, i], line[read, 1, b, i]
    for i in range(n):
        if A.wrap[i]:
            d = bus[S.QM, b, i] - bus[S.QD, b, i]
            bus[S.QM, b, i] = bus[S.QD, b, i] + (d - 2.0 * np.pi * np.floor((d + np.pi) / (2.0 * np.pi)))


@kernel
def _measure_rows(k, kk, A, bus):
    for b in range(bus.shape[1]):
        measure_row(b, k, kk, A, bus)


class SensorBank:
    """The sensor stage of B scenarios (models[b] None = ideal): parameters, the delay
    line (its state) and the noise tabulated per block of periods ahead
    (:meth:`noise_table`); :meth:`args` gives its kernel arguments for a block.

    :meth:`initial_state` and :meth:`measure` run the stage from Python on (B, n)
    arrays (the loop calls :func:`measure_row` from its kernels instead).
    """

    def __init__(self, models: Sequence[Sensors | None], n: int, period: float, wrap=None,
                 faults: Sequence[Sequence] | None = None):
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
        step = np.where(np.isfinite(counts), 2.0 * np.pi / counts, 0.0)           # Δ, rad (0: none)
        self.joint = np.ascontiguousarray(np.stack([step, self.q_bias, self.v_bias]))
        self.diff = np.array([m.velocity == "differentiated" for m in ms], dtype=np.bool_)
        self.alpha = np.array([np.exp(-m.velocity_bandwidth * self.T) for m in ms], dtype=float)
        self.latency = np.array([m.latency for m in ms], dtype=np.int64)
        self.L = int(self.latency.max(initial=0))
        self.noisy = bool(self.q_std.any() or self.v_std.any())
        self._noise = BlockNoise(np.concatenate([self.q_std, self.v_std], axis=1),
                                 [m.seed for m in ms], self.T) if self.noisy else None
        self.wrap = np.zeros(n, dtype=np.bool_) if wrap is None else np.asarray(wrap, dtype=np.bool_)
        self.line = np.zeros((self.L + 1, 2, self.B, n))
        self._silent = np.zeros((1, self.B, n))
        self._off = np.zeros((1, self.B, n), dtype=np.bool_)
        self.sensor_faults = [(b, f) for b, fs in enumerate(faults or [[]] * self.B) for f in fs if f.role == "sensor"]
        for b, f in self.sensor_faults:
            if f.kind == "velocity_sensor" and self.diff[b]:
                raise ParameterError(f"a velocity_sensor fault needs measured velocities (sensors.velocity = "
                                     f"'measured'); scenario {b}'s are differentiated from the positions")
        burst = any(f.kind == "encoder_noise" for _, f in self.sensor_faults)
        #: The sensor faults' extra noise: its own stream of each scenario's seed (2**40 + seed).
        self._burst = BlockNoise(np.ones((self.B, n)), [(1 << 40) + m.seed for m in ms], self.T) if burst else None
        # the ideal shortcut does not apply once a sensor fault changes the measurement
        self.ideal = self.ideal and not self.sensor_faults

    def noise_table(self, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray] | None:
        """White noise (n_q, n_v) of periods [k0, k1), each (K, B, n); None without noise."""
        if self._noise is None:
            return None
        x = self._noise.table(np.arange(k0, k1) * self.T)
        if x.ndim == 2:
            x = x[:, None]
        return x[..., :self.n], x[..., self.n:]

    def fault_tables(self, k0: int, k1: int) -> tuple:
        """The sensor faults' effect at the periods [k0, k1): (q_off, q_hold, q_std, z,
        v_off, v_hold), each (K, B, n) (see :class:`SensorArgs`; the fault's rule is its
        class's ``rule_active`` / ``rule_value``, as for every fault)."""
        K, B, n = k1 - k0, self.B, self.n
        t = (np.arange(k0, k1) * self.T).reshape(-1, 1)
        q_off, q_std, v_off = np.zeros((K, B, n)), np.zeros((K, B, n)), np.zeros((K, B, n))
        q_hold, v_hold = np.zeros((K, B, n), dtype=np.bool_), np.zeros((K, B, n), dtype=np.bool_)
        for b, f in self.sensor_faults:
            cls, p, j = type(f), type(f).parameters([f]), int(f.joint)
            a = cls.rule_active(t, p)[:, 0]
            if f.kind == "encoder_bias":
                q_off[:, b, j] += np.where(a, cls.rule_value(t, p)[:, 0], 0.0)
            elif f.kind == "frozen_encoder":
                q_hold[:, b, j] |= a
            elif f.kind == "encoder_noise":       # bursts add in variance
                q_std[:, b, j] = np.sqrt(q_std[:, b, j] ** 2 + np.where(a, cls.rule_value(t, p)[:, 0], 0.0) ** 2)
            elif f.frozen:
                v_hold[:, b, j] |= a
            else:
                v_off[:, b, j] += np.where(a, cls.rule_value(t, p)[:, 0], 0.0)
        z = self._burst.table(t[:, 0]) if self._burst is not None else np.zeros((K, B, n))
        return q_off, q_hold, q_std, np.ascontiguousarray(z.reshape(K, B, n)), v_off, v_hold

    def args(self, k0: int, k1: int) -> SensorArgs:
        """The kernel arguments for periods [k0, k1) (the block's noise and sensor faults tabulated)."""
        tab = self.noise_table(k0, k1)
        nq, nv = (self._silent, self._silent) if tab is None else (np.ascontiguousarray(tab[0]),
                                                                   np.ascontiguousarray(tab[1]))
        if self.sensor_faults:
            sf = self.fault_tables(k0, k1)
        else:
            sf = (self._silent, self._off, self._silent, self._silent, self._silent, self._off)
        return SensorArgs(self.ideal, self.joint, self.diff, self.alpha, self.latency, self.T, self.line,
                          self.noisy, nq, nv, self.wrap, bool(self.sensor_faults), *sf)

    def _bus(self, q, v, ref_q=None):
        bus = np.zeros((S.NSIG, self.B, self.n))
        bus[S.Q], bus[S.V] = q, v
        if ref_q is not None:
            bus[S.QD] = ref_q
        return bus

    def _once(self, k, q, v, noise, line):
        args = SensorArgs(False, self.joint, self.diff, self.alpha, self.latency, self.T, line, noise is not None,
                          self._silent if noise is None else np.ascontiguousarray(noise[0])[None],
                          self._silent if noise is None else np.ascontiguousarray(noise[1])[None],
                          np.zeros(self.n, dtype=np.bool_), False, self._silent, self._off, self._silent,
                          self._silent, self._silent, self._off)
        bus = self._bus(np.asarray(q, dtype=float), np.asarray(v, dtype=float))
        _measure_rows(k, 0, args, bus)
        return bus[S.QM].copy(), bus[S.VM].copy()

    def initial_state(self, q0: np.ndarray, v0: np.ndarray, noise=None) -> tuple[SensorState, np.ndarray, np.ndarray]:
        """The state after the first measurement (period 0), and that measurement."""
        line = np.zeros((self.L + 1, 2, self.B, self.n))
        qm, vm = self._once(0, q0, v0, noise, line)
        return SensorState(line, 1), qm, vm

    def measure(self, state: SensorState, q: np.ndarray, v: np.ndarray, noise=None):
        """One period: true (q, q̇) (B, n) -> (measured q, measured q̇, new state)."""
        line = state.line.copy()
        qm, vm = self._once(state.k, q, v, noise, line)
        return qm, vm, SensorState(line, state.k + 1)
