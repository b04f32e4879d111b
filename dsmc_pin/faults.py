"""Actuator faults: what reaches the joint, u_f, given the commanded torque u.

The paper's model (eq. 2) is loss of effectiveness, u_f = K u with K = diag(k_i),
0 <= k_i <= 1 (k_i = 0: total loss, the free-swinging joint of the introduction).
Beyond the paper, for fault-tolerance studies: an actuator stuck at a torque, an
additive bias, an intermittent loss, and a gradual drift of k_i.

Every fault acts on one joint from ``onset`` (s) until ``end`` (s, None = forever) and
knows when it is active (:meth:`active`), so results and plots can mark it.  Faults
compose: several faults on several joints.  On one joint they combine in a fixed
order, whatever order they are listed in: the product of all multiplicative factors
(loss, intermittent, drift), then the sum of all biases, then a stuck actuator
overrides everything (``u_f,i = torque``)::

    u_f = stuck ? τ_stuck : (Π k) · u + Σ b
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from .errors import ParameterError, UnknownNameError

__all__ = ["Fault", "LossOfEffectiveness", "StuckActuator", "BiasFault", "IntermittentFault",
           "DriftFault", "FaultBank", "paper_faults", "fault_from_dict", "FAULT_TYPES"]


def _check_time(name: str, value, allow_none=False):
    if value is None and allow_none:
        return None
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"fault {name} must be a number of seconds, got {value!r}") from None
    if not np.isfinite(v) or v < 0:
        raise ParameterError(f"fault {name} must be finite and >= 0 s, got {value!r}")
    return v


def _num(name: str, value) -> float:
    """``value`` as a float, or a ParameterError naming the field."""
    if isinstance(value, bool):
        raise ParameterError(f"fault {name} must be a number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"fault {name} must be a number, got {value!r}") from None


def _check_factor(name: str, value) -> float:
    v = _num(name, value)
    if not (np.isfinite(v) and 0.0 <= v <= 1.0):
        raise ParameterError(f"fault {name} must be in [0, 1] (0 = total loss, 1 = healthy), got {value!r}")
    return v


@dataclass(frozen=True)
class Fault:
    """Base of all faults: a joint (index or name) and an active window [onset, end)."""

    joint: int | str
    onset: float
    end: float | None = field(default=None, kw_only=True)

    kind = "fault"

    def __post_init__(self):
        object.__setattr__(self, "onset", _check_time("onset", self.onset))
        object.__setattr__(self, "end", _check_time("end", self.end, allow_none=True))
        if self.end is not None and self.end <= self.onset:
            raise ParameterError(f"fault end ({self.end} s) must be after its onset ({self.onset} s)")
        if isinstance(self.joint, bool) or not isinstance(self.joint, (int, np.integer, str)):
            raise ParameterError(f"fault joint must be an index or a joint name, got {self.joint!r}")

    def resolve(self, joint_names: Sequence[str]) -> "Fault":
        """A copy whose joint is an index into ``joint_names`` (names are looked up)."""
        n = len(joint_names)
        if isinstance(self.joint, str):
            if self.joint not in joint_names:
                raise UnknownNameError(f"fault on unknown joint {self.joint!r}; valid joints: {list(joint_names)}")
            return replace(self, joint=list(joint_names).index(self.joint))
        if not 0 <= int(self.joint) < n:
            raise UnknownNameError(f"fault on joint index {self.joint}; this arm has joints 0..{n - 1} "
                                   f"({list(joint_names)})")
        return replace(self, joint=int(self.joint))

    def window_active(self, t: float) -> bool:
        return t >= self.onset and (self.end is None or t < self.end)

    def active(self, t: float) -> bool:
        """True while the fault acts on its joint at time t (s)."""
        return self.window_active(t)

    def gain(self, t: float) -> float:
        """Multiplicative effectiveness at t while active (1 if the fault is not multiplicative)."""
        return 1.0

    def label(self) -> str:
        return f"{self.kind} on joint {self.joint} from {self.onset:g} s"

    def to_dict(self) -> dict:
        """The fault as a scenario-file table: ``{"type": "loss", "joint": 1, ...}``."""
        return {"type": self.kind, **{k: v for k, v in self.__dict__.items() if v is not None}}


@dataclass(frozen=True)
class LossOfEffectiveness(Fault):
    """u_f,i = k_i u_i, 0 <= k_i <= 1 (the paper's eq. 2)."""

    factor: float = 0.5
    kind = "loss"

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "factor", _check_factor("factor", self.factor))

    def gain(self, t):
        return self.factor

    def label(self):
        return f"k{self.joint} = {self.factor:g} from {self.onset:g} s"


@dataclass(frozen=True)
class StuckActuator(Fault):
    """u_f,i = torque (N·m): the actuator ignores its command."""

    torque: float = 0.0
    kind = "stuck"

    def __post_init__(self):
        super().__post_init__()
        if not np.isfinite(_num("torque", self.torque)):
            raise ParameterError(f"stuck torque must be finite, got {self.torque!r}")
        object.__setattr__(self, "torque", float(self.torque))

    def label(self):
        return f"joint {self.joint} stuck at {self.torque:g} N·m from {self.onset:g} s"


@dataclass(frozen=True)
class BiasFault(Fault):
    """u_f,i = u_i + bias (N·m)."""

    bias: float = 0.0
    kind = "bias"

    def __post_init__(self):
        super().__post_init__()
        if not np.isfinite(_num("bias", self.bias)):
            raise ParameterError(f"bias must be finite, got {self.bias!r}")
        object.__setattr__(self, "bias", float(self.bias))

    def label(self):
        return f"bias {self.bias:+g} N·m on joint {self.joint} from {self.onset:g} s"


@dataclass(frozen=True)
class IntermittentFault(Fault):
    """Loss of effectiveness k that comes and goes: active for the first ``duty``
    fraction of every ``period`` seconds after onset."""

    factor: float = 0.5
    period: float = 1.0
    duty: float = 0.5
    kind = "intermittent"

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "factor", _check_factor("factor", self.factor))
        if not (np.isfinite(_num("period", self.period)) and self.period > 0):
            raise ParameterError(f"intermittent fault period must be > 0 s, got {self.period!r}")
        if not (0 < _num("duty", self.duty) <= 1):
            raise ParameterError(f"intermittent fault duty must be in (0, 1], got {self.duty!r}")

    def active(self, t):
        if not self.window_active(t):
            return False
        phase = ((t - self.onset) / self.period + 1e-12) % 1.0
        return phase < self.duty

    def gain(self, t):
        return self.factor

    def label(self):
        return (f"k{self.joint} = {self.factor:g} intermittent ({self.duty:g} of {self.period:g} s) "
                f"from {self.onset:g} s")


@dataclass(frozen=True)
class DriftFault(Fault):
    """k_i(t) = max(floor, 1 − rate · (t − onset)): effectiveness degrading at ``rate`` per second."""

    rate: float = 0.1
    floor: float = 0.0
    kind = "drift"

    def __post_init__(self):
        super().__post_init__()
        if not (np.isfinite(_num("rate", self.rate)) and self.rate > 0):
            raise ParameterError(f"drift rate must be finite and > 0 per s, got {self.rate!r}")
        object.__setattr__(self, "floor", _check_factor("floor", self.floor))

    def gain(self, t):
        return max(self.floor, 1.0 - self.rate * (t - self.onset))

    def label(self):
        return f"k{self.joint} drifting −{self.rate:g}/s (floor {self.floor:g}) from {self.onset:g} s"


FAULT_TYPES = {c.kind: c for c in (LossOfEffectiveness, StuckActuator, BiasFault, IntermittentFault, DriftFault)}


def fault_from_dict(d: dict) -> Fault:
    """Build a fault from ``{"type": "loss", "joint": 1, "onset": 25, "factor": 0.5, ...}``."""
    d = dict(d)
    kind = d.pop("type", None)
    if kind not in FAULT_TYPES:
        raise UnknownNameError(f"unknown fault type {kind!r}; valid types: {sorted(FAULT_TYPES)}")
    cls = FAULT_TYPES[kind]
    allowed = {f for f in cls.__dataclass_fields__}
    kwargs = {}
    for k, v in d.items():
        if k not in allowed:
            raise UnknownNameError(f"unknown key {k!r} for a {kind!r} fault; valid keys: {sorted(allowed)}")
        kwargs[k] = v
    for req in ("joint", "onset"):
        if req not in kwargs:
            raise UnknownNameError(f"a {kind!r} fault needs the key {req!r}")
    return cls(**kwargs)


def paper_faults() -> list[Fault]:
    """Section 4: K = diag(0.6, 0.5); u2 faulty from t = 25 s, u1 from t = 30 s."""
    return [LossOfEffectiveness(1, 25.0, factor=0.5), LossOfEffectiveness(0, 30.0, factor=0.6)]


#: Relative distance (s per s) from a fault event within which FaultBank does not
#: reuse a cached effect (1e-9 of the time, far above the 1e-12 phase tolerance of
#: IntermittentFault and the rounding of k · dt).
_EVENT_MARGIN = 1e-9


class FaultBank:
    """All faults of a batch of B scenarios, evaluated together.

    ``faults[b]`` is the list of (resolved) faults of scenario b.  :meth:`apply`
    returns u_f for commanded torques of shape (B, n); :meth:`flags` the activity of
    every fault.  Between fault events the effect is piecewise constant and cached,
    so a step costs one multiply-add (nothing at all while no fault acts) unless a
    drift fault is evolving.  ``horizon`` (s), if given, is the end of the run: fault
    events after it are not listed (an intermittent fault has two per period).
    """

    def __init__(self, faults: Sequence[Sequence[Fault]], n: int, horizon: float | None = None):
        self.B, self.n = len(faults), n
        self.faults = [list(fs) for fs in faults]
        self.flat = [(b, f) for b, fs in enumerate(self.faults) for f in fs]
        self._times = sorted({t for _, f in self.flat for t in _event_times(f, horizon)})
        self._has_dynamic = any(isinstance(f, DriftFault) for _, f in self.flat)
        self._valid_from = np.inf
        self._valid_until = -np.inf
        self._cache = None
        # Every fault's parameters as arrays, in the order of `flat`, so that the
        # effect at a time is computed by a few array operations, not a loop.
        fl = [f for _, f in self.flat]
        self._b = np.array([b for b, _ in self.flat], dtype=np.intp)
        self._j = np.array([f.joint for f in fl], dtype=np.intp)
        self._onset = np.array([f.onset for f in fl], dtype=float)
        self._end = np.array([np.inf if f.end is None else f.end for f in fl], dtype=float)
        kinds = [type(f) for f in fl]
        self._stuck = np.flatnonzero([issubclass(k, StuckActuator) for k in kinds])
        self._bias = np.flatnonzero([issubclass(k, BiasFault) for k in kinds])
        self._inter = np.flatnonzero([issubclass(k, IntermittentFault) for k in kinds])
        self._drift = np.flatnonzero([issubclass(k, DriftFault) for k in kinds])
        # Multiplicative faults: every other kind (loss, intermittent, drift, and
        # subclasses of Fault that only override gain()).
        known = (StuckActuator, BiasFault)
        self._mult = np.flatnonzero([not issubclass(k, known) for k in kinds])
        self._generic = [i for i, k in enumerate(kinds)
                         if k not in (StuckActuator, BiasFault, IntermittentFault, DriftFault, LossOfEffectiveness)]
        self._bias_val = np.array([fl[i].bias for i in self._bias], dtype=float)
        self._stuck_val = np.array([fl[i].torque for i in self._stuck], dtype=float)
        self._i_period = np.array([fl[i].period for i in self._inter], dtype=float)
        self._i_duty = np.array([fl[i].duty for i in self._inter], dtype=float)
        self._d_rate = np.array([fl[i].rate for i in self._drift], dtype=float)
        self._d_floor = np.array([fl[i].floor for i in self._drift], dtype=float)
        self._gain_const = np.array([fl[i].gain(0.0) if isinstance(fl[i], (LossOfEffectiveness, IntermittentFault))
                                     else 1.0 for i in range(len(fl))], dtype=float)

    @property
    def empty(self) -> bool:
        return not self.flat

    def _active(self, t: float) -> np.ndarray:
        """Fault.active(t) of every fault (same floating-point tests, vectorised)."""
        act = (t >= self._onset) & (t < self._end)
        if self._inter.size:
            i = self._inter
            phase = ((t - self._onset[i]) / self._i_period + 1e-12) % 1.0
            act[i] &= phase < self._i_duty
        for i in self._generic:  # user subclasses may define their own activity
            act[i] = self.flat[i][1].active(t)
        return act

    def _compute(self, t: float):
        B, n = self.B, self.n
        K = np.ones((B, n))
        bias = np.zeros((B, n))
        stuck = np.zeros((B, n), dtype=bool)
        stuck_val = np.zeros((B, n))
        flags = self._active(t)
        gains = self._gain_const.copy()
        if self._drift.size:
            i = self._drift
            gains[i] = np.maximum(self._d_floor, 1.0 - self._d_rate * (t - self._onset[i]))
        for i in self._generic:
            gains[i] = self.flat[i][1].gain(t)
        m = self._mult[flags[self._mult]]
        if m.size:  # in the order of `flat`, as K[b, j] *= gain one fault at a time
            np.multiply.at(K, (self._b[m], self._j[m]), gains[m])
        sel = flags[self._bias]
        if sel.any():
            i = self._bias[sel]
            np.add.at(bias, (self._b[i], self._j[i]), self._bias_val[sel])
        for i, v in zip(self._stuck[flags[self._stuck]], self._stuck_val[flags[self._stuck]]):
            stuck[self._b[i], self._j[i]], stuck_val[self._b[i], self._j[i]] = True, v
        # How apply() can skip work: with K = 1 and no bias, K·u + b is u (up to the
        # sign of a zero), so the commanded torque passes through unchanged.
        plain = not m.size or bool(np.all(K == 1.0))
        no_bias = not bias.any()
        return K, bias, (stuck if stuck.any() else None), stuck_val, flags, plain, no_bias

    def _effect(self, t: float):
        if not (self._valid_from <= t < self._valid_until):
            self._cache = self._compute(t)
            dynamic = self._has_dynamic and bool(self._cache[4][self._drift].any())
            i = bisect.bisect_right(self._times, t)
            lo = self._times[i - 1] if i > 0 else -np.inf
            hi = self._times[i] if i < len(self._times) else np.inf
            # The cached effect is reused only strictly inside (lo, hi), away from the
            # events by a margin: an intermittent fault's activity is decided by its
            # phase test, which near a nominal event time onset + k·period can fall on
            # either side of it.  Times within the margin are evaluated afresh, so the
            # effect is a function of t alone (not of which times were asked before,
            # which would make a scenario's numbers depend on the rest of its batch).
            if lo > -np.inf:
                lo += _EVENT_MARGIN * max(1.0, abs(lo))
            if hi < np.inf:
                hi -= _EVENT_MARGIN * max(1.0, abs(hi))
            if dynamic or not (lo <= t < hi):
                # recompute at every call while a drift evolves, and near events
                self._valid_from, self._valid_until = np.inf, -np.inf
            else:
                self._valid_from, self._valid_until = lo, hi
        return self._cache

    def apply(self, t: float, u: np.ndarray) -> np.ndarray:
        """u_f at time t for commanded torques ``u`` of shape (B, n).

        Returns ``u`` itself while no fault changes it (the caller must not modify it).
        """
        if not self.flat:
            return u
        if self._valid_from <= t < self._valid_until:
            K, bias, stuck, stuck_val, _, plain, no_bias = self._cache
        else:
            K, bias, stuck, stuck_val, _, plain, no_bias = self._effect(t)
        if plain and no_bias and stuck is None:
            return u
        uf = u if plain else K * u
        if not no_bias:
            uf = uf + bias
        if stuck is not None:
            uf = np.where(stuck, stuck_val, uf)
        return uf

    def flags(self, t: float) -> np.ndarray:
        """Activity of every fault at t, in the order of :attr:`flat`."""
        if not self.flat:
            return np.zeros(0, dtype=bool)
        return self._effect(t)[4]

    def effectiveness(self, t: float) -> np.ndarray:
        """The true K(t) (B, n) (multiplicative part only), for comparing with k̂."""
        if not self.flat:
            return np.ones((self.B, self.n))
        return self._effect(t)[0]


def _event_times(f: Fault, horizon: float | None = None) -> list[float]:
    times = [f.onset] + ([f.end] if f.end is not None else [])
    if isinstance(f, IntermittentFault):
        stop = f.end if f.end is not None else f.onset + 1e4 * f.period
        if horizon is not None:
            # One period past the end of the run keeps the last window closed.
            stop = min(stop, max(horizon, f.onset) + f.period)
        k = 0
        while f.onset + k * f.period < stop and k < 200000:
            times.append(f.onset + k * f.period)
            times.append(f.onset + (k + f.duty) * f.period)
            k += 1
    return times
