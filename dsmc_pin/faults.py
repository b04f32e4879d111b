"""Actuator faults: what reaches the joint, u_f, given the torque u the actuator delivers.

The paper's model (eq. 2) is loss of effectiveness, u_f = K u with K = diag(k_i),
0 <= k_i <= 1 (k_i = 0: total loss, the free-swinging joint of the introduction).
Beyond the paper, for fault-tolerance studies: an actuator stuck at a torque, an
additive bias, an intermittent loss, and a gradual drift of k_i.

Every fault acts on one joint from ``onset`` (s) until ``end`` (s, None = forever).
Each fault type states its rule **once**, as two vectorised class methods over a
table of times (K, 1) and the parameters of F faults of that type (1, F):

* ``rule_active(t, p) -> (K, F) bool``: when the fault acts;
* ``rule_value(t, p) -> (K, F)``: its gain (``role = "gain"``), its additive torque
  (``role = "bias"``, N·m) or the torque it imposes (``role = "override"``, N·m).

The scalar methods (:meth:`Fault.active`, :meth:`Fault.gain`) and the batched
:class:`FaultBank` both call these rules, so there is no second copy of any rule.
Faults compose: several faults on several joints.  On one joint they combine in a
fixed order, whatever order they are listed in: the product of all gains, then the
sum of all biases, then a stuck actuator overrides everything (``u_f,i = torque``)::

    u_f = stuck ? τ_stuck : (Π k) · u + Σ b

Faults are pure functions of time, so the simulator tabulates their effect for a
block of plant steps at once (:meth:`FaultBank.table`, vectorised numpy) and applies
the table's row at each plant step with one compiled kernel (:func:`fault_effect`,
the one place the composition rule above is applied).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any, ClassVar, NamedTuple

import numpy as np

from .errors import ParameterError, UnknownNameError
from .jit import array_kernel, kernel

__all__ = ["Fault", "LossOfEffectiveness", "StuckActuator", "BiasFault", "IntermittentFault",
           "DriftFault", "LockedJoint", "FaultBank", "FaultEffect", "FaultArgs", "fault_effect", "effect_row",
           "paper_faults", "fault_from_dict", "FAULT_TYPES", "ROLES", "Backlash", "BacklashArgs", "backlash_row",
           "EncoderBias", "FrozenEncoder", "EncoderNoise", "VelocitySensorFault", "SENSOR_FAULTS"]


def _check_time(name: str, value, allow_none=False):
    if value is None and allow_none:
        return None
    if isinstance(value, bool):
        raise ParameterError(f"fault {name} must be a number of seconds, got {value!r}")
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


#: What a fault acts on, by role, and the stage that applies it (the one table of roles):
#: the fault stage's effect u_f = stuck ? τ_s : k·u + b (gain, bias, override), the
#: plant's constraint (lock), the transmission stage (faults with a state of their own,
#: :mod:`dsmc_pin.transmission`) and the sensor stage (what the controller measures,
#: :mod:`dsmc_pin.sensors`).
ROLES = {"gain": "fault stage: effectiveness k", "bias": "fault stage: added torque",
         "override": "fault stage: the torque imposed", "lock": "plant: the joint held",
         "transmission": "transmission stage: a state of its own", "sensor": "sensor stage: the measurement"}
#: Every fault type by its ``kind`` (the name in scenario files), registered by defining it.
FAULT_TYPES: dict[str, type[Fault]] = {}


def _window(t: np.ndarray, p: dict) -> np.ndarray:
    """onset <= t < end, (K, F)."""
    return (t >= p["onset"]) & (t < p["end"])


@dataclass(frozen=True)
class Fault:
    """Base of all faults: a joint (index or name) and an active window [onset, end).

    A new fault type sets ``kind`` and ``role`` and overrides :meth:`rule_value` (and
    :meth:`rule_active` if it is not simply active over its window); its dataclass
    fields are handed to the rules as arrays named after the fields.
    """

    joint: int | str
    onset: float
    end: float | None = field(default=None, kw_only=True)

    kind: ClassVar[str] = "fault"
    role: ClassVar[str] = "gain"        # one of ROLES
    #: A fault of role "transmission": its row kernel (dsmc_pin.transmission).
    kernel: ClassVar[Any] = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "kind" in cls.__dict__:              # a concrete fault type: usable by name everywhere
            if cls.role not in ROLES:
                raise ParameterError(f"fault type {cls.__name__}: role {cls.role!r} unknown; valid: {sorted(ROLES)}")
            FAULT_TYPES[cls.kind] = cls

    def __post_init__(self):
        object.__setattr__(self, "onset", _check_time("onset", self.onset))
        object.__setattr__(self, "end", _check_time("end", self.end, allow_none=True))
        if self.end is not None and self.end <= self.onset:
            raise ParameterError(f"fault end ({self.end} s) must be after its onset ({self.onset} s)")
        if isinstance(self.joint, bool) or not isinstance(self.joint, (int, np.integer, str)):
            raise ParameterError(f"fault joint must be an index or a joint name, got {self.joint!r}")

    # ------------------------------------------------------------------ the rules (vectorised)
    @classmethod
    def rule_active(cls, t: np.ndarray, p: dict) -> np.ndarray:
        """(K, F) bool: is each fault acting at each time (t (K, 1), parameters (1, F))."""
        return _window(t, p)

    @classmethod
    def rule_value(cls, t: np.ndarray, p: dict) -> np.ndarray:
        """(K, F): gain, bias or imposed torque while active (see the module doc)."""
        return np.ones(np.broadcast_shapes(t.shape, p["onset"].shape))

    @classmethod
    def parameters(cls, faults: Sequence[Fault]) -> dict:
        """The fields of F faults of this type as (1, F) float arrays (end None -> inf)."""
        out = {}
        for f in fields(cls):
            if f.name == "joint":
                continue
            vals = [getattr(x, f.name) for x in faults]
            if f.name == "end":
                vals = [np.inf if v is None else v for v in vals]
            out[f.name] = np.asarray(vals, dtype=float)[None, :]
        return out

    # ------------------------------------------------------------------ scalar views of the rules
    def active(self, t: float) -> bool:
        """True while the fault acts on its joint at time t (s)."""
        return bool(type(self).rule_active(np.array([[float(t)]]), type(self).parameters([self]))[0, 0])

    def gain(self, t: float) -> float:
        """Multiplicative effectiveness at t while active (1 if the fault is not a gain)."""
        if self.role != "gain":
            return 1.0
        return float(type(self).rule_value(np.array([[float(t)]]), type(self).parameters([self]))[0, 0])

    def resolve(self, joint_names: Sequence[str]) -> Fault:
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

    def joint_label(self, joint_names: Sequence[str] | None = None) -> str:
        """The joint as a person reads it: its URDF name when known, else ``joint[i]``."""
        if isinstance(self.joint, str):
            return self.joint
        if joint_names is not None and 0 <= int(self.joint) < len(joint_names):
            return str(joint_names[int(self.joint)])
        return f"joint[{int(self.joint)}]"

    @staticmethod
    def transmission_args(faults: Sequence[Fault], first: np.ndarray) -> Any:
        """A fault of role "transmission": its kernel's arguments for the batch's faults of
        its kind (``first``: scenario b's are first[b]..first[b + 1] − 1), at rest."""
        raise NotImplementedError

    def describe(self, joint: str) -> str:
        """What the fault does, for a person (``joint`` is the joint's label)."""
        return f"{self.kind} on {joint}"

    def label(self, joint_names: Sequence[str] | None = None) -> str:
        """E.g. ``"joint2: k = 0.5 from 25 s"`` (the joint by its URDF name)."""
        return f"{self.joint_label(joint_names)}: {self.describe('')}{self._window_text()}".replace(":  ", ": ")

    def _window_text(self) -> str:
        return f" from {self.onset:g} s" + (f" to {self.end:g} s" if self.end is not None else "")

    def to_dict(self) -> dict:
        """The fault as a scenario-file table: ``{"type": "loss", "joint": 1, ...}``."""
        return {"type": self.kind, **{k: v for k, v in self.__dict__.items() if v is not None}}


@dataclass(frozen=True)
class LossOfEffectiveness(Fault):
    """u_f,i = k_i u_i, 0 <= k_i <= 1 (the paper's eq. 2)."""

    factor: float = 0.5
    kind: ClassVar[str] = "loss"
    role: ClassVar[str] = "gain"

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "factor", _check_factor("factor", self.factor))

    @classmethod
    def rule_value(cls, t, p):
        return np.broadcast_to(p["factor"], np.broadcast_shapes(t.shape, p["factor"].shape))

    def describe(self, joint):
        return f"k = {self.factor:g}"


@dataclass(frozen=True)
class StuckActuator(Fault):
    """u_f,i = torque (N·m): the actuator ignores its command."""

    torque: float = 0.0
    kind: ClassVar[str] = "stuck"
    role: ClassVar[str] = "override"

    def __post_init__(self):
        super().__post_init__()
        if not np.isfinite(_num("torque", self.torque)):
            raise ParameterError(f"stuck torque must be finite, got {self.torque!r}")
        object.__setattr__(self, "torque", float(self.torque))

    @classmethod
    def rule_value(cls, t, p):
        return np.broadcast_to(p["torque"], np.broadcast_shapes(t.shape, p["torque"].shape))

    def describe(self, joint):
        return f"stuck at {self.torque:g} N·m"


@dataclass(frozen=True)
class BiasFault(Fault):
    """u_f,i = u_i + bias (N·m)."""

    bias: float = 0.0
    kind: ClassVar[str] = "bias"
    role: ClassVar[str] = "bias"

    def __post_init__(self):
        super().__post_init__()
        if not np.isfinite(_num("bias", self.bias)):
            raise ParameterError(f"bias must be finite, got {self.bias!r}")
        object.__setattr__(self, "bias", float(self.bias))

    @classmethod
    def rule_value(cls, t, p):
        return np.broadcast_to(p["bias"], np.broadcast_shapes(t.shape, p["bias"].shape))

    def describe(self, joint):
        return f"bias {self.bias:+g} N·m"


@dataclass(frozen=True)
class IntermittentFault(Fault):
    """Loss of effectiveness k that comes and goes: active for the first ``duty``
    fraction of every ``period`` seconds after onset."""

    factor: float = 0.5
    period: float = 1.0
    duty: float = 0.5
    kind: ClassVar[str] = "intermittent"
    role: ClassVar[str] = "gain"

    def __post_init__(self):
        super().__post_init__()
        object.__setattr__(self, "factor", _check_factor("factor", self.factor))
        if not (np.isfinite(_num("period", self.period)) and self.period > 0):
            raise ParameterError(f"intermittent fault period must be > 0 s, got {self.period!r}")
        if not (0 < _num("duty", self.duty) <= 1):
            raise ParameterError(f"intermittent fault duty must be in (0, 1], got {self.duty!r}")

    @classmethod
    def rule_active(cls, t, p):
        # The 1e-12 margin keeps (k·dt − onset)/period from rounding just below an integer.
        phase = ((t - p["onset"]) / p["period"] + 1e-12) % 1.0
        return _window(t, p) & (phase < p["duty"])

    @classmethod
    def rule_value(cls, t, p):
        return np.broadcast_to(p["factor"], np.broadcast_shapes(t.shape, p["factor"].shape))

    def describe(self, joint):
        return f"k = {self.factor:g} intermittent ({self.duty:g} of {self.period:g} s)"


@dataclass(frozen=True)
class DriftFault(Fault):
    """k_i(t) = max(floor, 1 − rate · (t − onset)): effectiveness degrading at ``rate`` per second."""

    rate: float = 0.1
    floor: float = 0.0
    kind: ClassVar[str] = "drift"
    role: ClassVar[str] = "gain"

    def __post_init__(self):
        super().__post_init__()
        if not (np.isfinite(_num("rate", self.rate)) and self.rate > 0):
            raise ParameterError(f"drift rate must be finite and > 0 per s, got {self.rate!r}")
        object.__setattr__(self, "floor", _check_factor("floor", self.floor))

    @classmethod
    def rule_value(cls, t, p):
        return np.maximum(p["floor"], 1.0 - p["rate"] * (t - p["onset"]))

    def describe(self, joint):
        return f"k drifting −{self.rate:g}/s (floor {self.floor:g})"


@dataclass(frozen=True)
class LockedJoint(Fault):
    """Position fault: from its onset the joint is held at the angle it has then, whatever
    the torque (a seized gearbox or an engaged brake).  The plant moves on the dynamics
    reduced by the constraint q̇_i = 0 (dsmc_pin/plant.py), its velocity is removed by the
    impulse the lock applies at onset, and the result records the lock's reaction
    torque (``signals["lock_torque"]``).  Torque faults on the same joint have no effect
    while it is locked."""

    kind: ClassVar[str] = "locked"
    role: ClassVar[str] = "lock"

    def describe(self, joint):
        return "locked"


# ---------------------------------------------------------------------------- sensor faults
@dataclass(frozen=True)
class EncoderBias(Fault):
    """The joint's encoder reads ``offset`` rad too much from onset to end (a slipped or
    re-zeroed encoder): q_m = encoder(q) + offset.  Applied by the sensor stage."""

    offset: float = 0.05
    kind: ClassVar[str] = "encoder_bias"
    role: ClassVar[str] = "sensor"

    def __post_init__(self):
        super().__post_init__()
        if not np.isfinite(_num("offset", self.offset)):
            raise ParameterError(f"encoder bias offset must be finite (rad), got {self.offset!r}")
        object.__setattr__(self, "offset", float(self.offset))

    @classmethod
    def rule_value(cls, t, p):
        return np.broadcast_to(p["offset"], np.broadcast_shapes(t.shape, p["offset"].shape))

    def describe(self, joint):
        return f"encoder reads {self.offset:+g} rad"


@dataclass(frozen=True)
class FrozenEncoder(Fault):
    """The joint's encoder output holds its last reading before the onset, until the end
    (a stuck encoder or a lost count); a velocity differentiated from it then reads 0.
    Applied by the sensor stage."""

    kind: ClassVar[str] = "frozen_encoder"
    role: ClassVar[str] = "sensor"

    def describe(self, joint):
        return "encoder frozen"


@dataclass(frozen=True)
class EncoderNoise(Fault):
    """A burst of extra white noise of ``std`` rad on the joint's encoder from onset to
    end (electrical interference), seeded like the sensors' own noise.  Applied by the
    sensor stage."""

    std: float = 1e-3
    kind: ClassVar[str] = "encoder_noise"
    role: ClassVar[str] = "sensor"

    def __post_init__(self):
        super().__post_init__()
        v = _num("std", self.std)
        if not (np.isfinite(v) and v > 0):
            raise ParameterError(f"encoder noise std must be finite and > 0 (rad), got {self.std!r}")
        object.__setattr__(self, "std", v)

    @classmethod
    def rule_value(cls, t, p):
        return np.broadcast_to(p["std"], np.broadcast_shapes(t.shape, p["std"].shape))

    def describe(self, joint):
        return f"encoder noise {self.std:g} rad"


@dataclass(frozen=True)
class VelocitySensorFault(Fault):
    """The joint's measured velocity (sensors with ``velocity = "measured"``: a tachometer)
    reads ``offset`` rad/s too much, or holds its last reading before the onset with
    ``frozen``, from onset to end.  Applied by the sensor stage."""

    offset: float = 0.0
    frozen: bool = False
    kind: ClassVar[str] = "velocity_sensor"
    role: ClassVar[str] = "sensor"

    def __post_init__(self):
        super().__post_init__()
        if not np.isfinite(_num("offset", self.offset)):
            raise ParameterError(f"velocity sensor offset must be finite (rad/s), got {self.offset!r}")
        if not isinstance(self.frozen, (bool, np.bool_)):
            raise ParameterError(f"velocity sensor frozen must be true or false, got {self.frozen!r}")
        if not self.frozen and self.offset == 0.0:
            raise ParameterError("a velocity sensor fault needs an offset (rad/s) or frozen = true")
        object.__setattr__(self, "offset", float(self.offset))

    @classmethod
    def rule_value(cls, t, p):
        return np.broadcast_to(p["offset"], np.broadcast_shapes(t.shape, p["offset"].shape))

    def describe(self, joint):
        return "velocity sensor frozen" if self.frozen else f"velocity sensor reads {self.offset:+g} rad/s"


#: The sensor faults, by what they do to the measurement (the sensor stage's table).
SENSOR_FAULTS = {"q_offset": EncoderBias, "q_hold": FrozenEncoder, "q_noise": EncoderNoise,
                 "v_fault": VelocitySensorFault}


# ---------------------------------------------------------------------------- transmission faults
@dataclass(frozen=True)
class Backlash(Fault):
    """Play of ``gap`` rad in the joint's gear train: when the torque reverses, the motor
    side (inertia ``motor_inertia``, kg·m², seen at the joint) crosses the gap under the
    torque alone and nothing reaches the link until it closes (a dead zone in position).

    Per plant step dt, with x ∈ [−g/2, g/2] the motor side's position in the gap relative
    to the link and w its rate: while in contact on the side the torque pushes (x = ±g/2)
    the torque passes (rigid contact); otherwise the link receives nothing, ẇ = u / J_m
    and x advances (the link's own acceleration is neglected beside the light motor's),
    and at the other wall the contact closes again (a plastic impact: w = 0).  At its
    onset the train is in contact on the side of the torque it carries.  Applied by the
    transmission stage (:mod:`dsmc_pin.transmission`) with :func:`backlash_row`.
    """

    gap: float = 0.01
    motor_inertia: float = 1e-3
    kind: ClassVar[str] = "backlash"
    role: ClassVar[str] = "transmission"

    def __post_init__(self):
        super().__post_init__()
        for name in ("gap", "motor_inertia"):
            v = _num(name, getattr(self, name))
            if not (np.isfinite(v) and v > 0):
                raise ParameterError(f"backlash {name} must be finite and > 0, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)

    def describe(self, joint):
        return f"backlash {self.gap:g} rad"

    @staticmethod
    def transmission_args(faults: Sequence[Fault], first: np.ndarray) -> BacklashArgs:
        """The kernel arguments of the batch's backlash faults (``first``: scenario b's are
        first[b]..first[b + 1] − 1), state at rest; ``active`` is filled per block."""
        F = len(faults)
        own = [f for f in faults if isinstance(f, Backlash)]
        assert len(own) == F, "transmission_args is called with the faults of its own kind"
        gaps = [float(f.gap) for f in own]
        inertias = [float(f.motor_inertia) for f in own]
        return BacklashArgs(first, np.array([int(f.joint) for f in faults], dtype=np.int64),
                            0.5 * np.array(gaps), 1.0 / np.array(inertias),
                            np.zeros((1, F), dtype=np.bool_), np.zeros(F), np.zeros(F), np.full(F, _NOT_STARTED))


_NOT_STARTED = 2.0


class BacklashArgs(NamedTuple):
    """The backlash faults of a batch as kernel arguments (state written in place)."""

    first: np.ndarray         # (B + 1,)
    joint: np.ndarray         # (F,) int64
    half_gap: np.ndarray      # (F,) rad
    inv_inertia: np.ndarray   # (F,) 1/(kg·m²)
    active: np.ndarray        # (K·m, F) bool, this block
    x: np.ndarray             # (F,) state: position in the gap, rad
    w: np.ndarray             # (F,) state: its rate, rad/s
    side: np.ndarray          # (F,) state: +1, −1 in contact, 0 crossing, 2 not started


@kernel
def backlash_row(b, c, jj, X, u, P):
    """The backlash faults of scenario b at plant step jj on the torque u (n,), N·m
    (see :class:`Backlash`); P.dt is the plant's step."""
    for f in range(X.first[b], X.first[b + 1]):
        if not X.active[jj, f]:
            X.side[f], X.w[f] = _NOT_STARTED, 0.0          # re-engages at its next onset
            continue
        j = X.joint[f]
        tau = u[j]
        push = 1.0 if tau > 0.0 else (-1.0 if tau < 0.0 else 0.0)
        if X.side[f] == _NOT_STARTED:                       # onset: in contact on the torque's side
            X.side[f] = push if push != 0.0 else 1.0
            X.x[f] = X.side[f] * X.half_gap[f]
        if X.side[f] != 0.0 and (push == X.side[f] or push == 0.0):
            continue                                        # in contact, pushing: the torque passes
        X.side[f] = 0.0                                     # crossing the gap: nothing reaches the link
        X.w[f] += P.dt * tau * X.inv_inertia[f]
        X.x[f] += P.dt * X.w[f]
        if X.x[f] >= X.half_gap[f]:
            X.x[f], X.w[f], X.side[f] = X.half_gap[f], 0.0, 1.0
        elif X.x[f] <= -X.half_gap[f]:
            X.x[f], X.w[f], X.side[f] = -X.half_gap[f], 0.0, -1.0
        u[j] = 0.0


Backlash.kernel = backlash_row


def fault_from_dict(d: dict) -> Fault:
    """Build a fault from ``{"type": "loss", "joint": 1, "onset": 25, "factor": 0.5, ...}``."""
    if not isinstance(d, dict):
        raise ParameterError(f"a fault must be a table, got {type(d).__name__}")
    d = dict(d)
    kind = d.pop("type", None)
    if kind not in FAULT_TYPES:
        raise UnknownNameError(f"unknown fault type {kind!r}; valid types: {sorted(FAULT_TYPES)}")
    cls = FAULT_TYPES[kind]
    allowed = {f.name for f in fields(cls)}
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


class FaultEffect(NamedTuple):
    """The faults' effect at K times on B scenarios: u_f = where(stuck, stuck_torque, gain·u + bias)."""

    gain: np.ndarray          # (K, B, n) Π k of the active gain faults (1 when healthy)
    bias: np.ndarray          # (K, B, n) Σ of the active biases, N·m
    stuck: np.ndarray | None  # (K, B, n) bool, None when no override fault is active in the block
    stuck_torque: np.ndarray  # (K, B, n) N·m
    flags: np.ndarray         # (K, F) activity of every fault, in the order of FaultBank.flat
    locked: np.ndarray | None = None   # (K, B, n) bool: joints held by a position fault


@array_kernel
def fault_effect(gain, bias, stuck, stuck_torque, i, u):
    """The tabulated faults' effect at row ``i`` of a table on torques ``u`` (B, n), N·m::

        u_f = stuck ? τ_stuck : k · u + b

    gain, bias, stuck_torque : (K, B, n) tables (:class:`FaultEffect`); stuck : (K, B, n)
    bool or None (no override in the table).  A free-swinging joint is k = 0.
    """
    B, n = u.shape
    out = np.empty((B, n))
    for b in range(B):
        for j in range(n):
            out[b, j] = gain[i, b, j] * u[b, j] + bias[i, b, j]
            if stuck is not None:           # resolved when compiling: None has its own version
                if stuck[i, b, j]:
                    out[b, j] = stuck_torque[i, b, j]
    return out


class FaultArgs(NamedTuple):
    """The fault stage's kernel arguments for one block of plant steps (a table row per
    step: row kk·m + j for plant step j of period kk of the block; see :class:`FaultEffect`)."""

    any: bool                 # any fault in the batch (else u_f = u)
    gain: np.ndarray          # (K·m, B, n)
    bias: np.ndarray          # (K·m, B, n) N·m
    stuck: np.ndarray         # (K·m, B, n) bool (or (1, B, n) False: no override in the block)
    stuck_torque: np.ndarray  # (K·m, B, n) N·m
    has_stuck: bool
    locked: np.ndarray        # (K·m, B, n) bool (or (1, B, n) False: no lock in the block)
    has_lock: bool
    flags: np.ndarray         # (K·m, F) activity of every fault of the batch (FaultBank.flat order)
    first: np.ndarray         # (B + 1,) the faults of scenario b are flat[first[b]:first[b + 1]]


@kernel
def effect_row(b, jj, F, u, out):
    """The faults' effect on scenario b at table row jj: out = u_f of the actuator's
    torque u (n,), N·m (the composition rule of the module doc: stuck ? τ_stuck : k·u + b)."""
    for j in range(u.shape[0]):
        if F.any:
            x = F.gain[jj, b, j] * u[j] + F.bias[jj, b, j]
            if F.has_stuck and F.stuck[jj, b, j]:
                x = F.stuck_torque[jj, b, j]
            out[j] = x
        else:
            out[j] = u[j]


class FaultBank:
    """All faults of a batch of B scenarios (``faults[b]``: the resolved faults of scenario b).

    :meth:`table` evaluates every fault's rule at a block of times with one vectorised
    call per fault type; :meth:`apply_table` combines an effect with torques.  The
    single-time methods :meth:`apply`, :meth:`flags` and :meth:`effectiveness` are the
    same computation on a table of one time.
    """

    def __init__(self, faults: Sequence[Sequence[Fault]], n: int, horizon: float | None = None):
        self.B, self.n = len(faults), n
        self.faults = [list(fs) for fs in faults]
        self.flat = [(b, f) for b, fs in enumerate(self.faults) for f in fs]
        for _, f in self.flat:
            if isinstance(f.joint, str) or not 0 <= int(f.joint) < n:
                raise UnknownNameError(f"fault {f!r} must be resolved to a joint index 0..{n - 1} "
                                       "(Fault.resolve(joint_names))")
        groups: dict[type[Fault], list[int]] = {}
        for i, (_, f) in enumerate(self.flat):
            groups.setdefault(type(f), []).append(i)
        # One entry per fault type: its class, the indices into `flat`, its parameters (1, F).
        self._groups = [(cls, np.asarray(idx), cls.parameters([self.flat[i][1] for i in idx]))
                        for cls, idx in groups.items()]
        self._b = np.array([b for b, _ in self.flat], dtype=np.intp)
        self._j = np.array([int(f.joint) for _, f in self.flat], dtype=np.intp)
        self._role = np.array([f.role for _, f in self.flat])
        bad = sorted({r for r in self._role if r not in ROLES})
        if bad:
            raise ParameterError(f"fault role(s) {bad} unknown; valid: {sorted(ROLES)}")

    @property
    def empty(self) -> bool:
        return not self.flat

    def args(self, times) -> FaultArgs:
        """The kernel arguments for the plant steps at ``times`` (K·m,) (one table row each)."""
        B, n = self.B, self.n
        first = np.zeros(B + 1, dtype=np.int64)
        for b, _ in self.flat:
            first[b + 1:] += 1
        if self.empty:
            one, zero, no = np.ones((1, B, n)), np.zeros((1, B, n)), np.zeros((1, B, n), dtype=np.bool_)
            return FaultArgs(False, one, zero, no, zero, False, no, False, np.zeros((1, 0), dtype=np.bool_), first)
        e = self.table(times)
        no = np.zeros((1, B, n), dtype=np.bool_)
        return FaultArgs(True, e.gain, e.bias, no if e.stuck is None else e.stuck, e.stuck_torque, e.stuck is not None,
                         no if e.locked is None else e.locked, e.locked is not None, e.flags, first)

    def table(self, times) -> FaultEffect:
        """The effect at every time of ``times`` (K,) (see :class:`FaultEffect`)."""
        t = np.asarray(times, dtype=float).reshape(-1, 1)
        K, F = t.shape[0], len(self.flat)
        active = np.zeros((K, F), dtype=bool)
        value = np.zeros((K, F))
        for cls, idx, p in self._groups:
            active[:, idx] = cls.rule_active(t, p)
            value[:, idx] = cls.rule_value(t, p)
        gain = np.ones((K, self.B, self.n))
        bias = np.zeros((K, self.B, self.n))
        stuck = np.zeros((K, self.B, self.n), dtype=bool)
        stuck_torque = np.zeros((K, self.B, self.n))
        locked = np.zeros((K, self.B, self.n), dtype=bool)
        for i in range(F):        # F is the number of faults in the batch: a short loop per block
            b, j, a = self._b[i], self._j[i], active[:, i]
            if self._role[i] == "gain":
                gain[:, b, j] *= np.where(a, value[:, i], 1.0)
            elif self._role[i] == "bias":
                bias[:, b, j] += np.where(a, value[:, i], 0.0)
            elif self._role[i] == "lock":
                locked[:, b, j] |= a
            elif self._role[i] == "override":   # a later override wins over an earlier one on the same joint
                stuck_torque[:, b, j] = np.where(a, value[:, i], stuck_torque[:, b, j])
                stuck[:, b, j] |= a
            # "transmission" and "sensor" faults are applied by their own stages (their activity is in flags)
        return FaultEffect(gain, bias, stuck if stuck.any() else None, stuck_torque, active,
                           locked if locked.any() else None)

    @staticmethod
    def apply_effect(effect: FaultEffect, i: int, u: np.ndarray) -> np.ndarray:
        """u_f at row i of a table for torques ``u`` (B, n) (one :func:`fault_effect` call)."""
        return fault_effect(effect.gain, effect.bias, effect.stuck, effect.stuck_torque, i, u)

    def apply(self, t: float, u: np.ndarray) -> np.ndarray:
        """u_f at time t for torques ``u`` of shape (B, n)."""
        if self.empty:
            return u
        return self.apply_effect(self.table([t]), 0, u)

    def flags(self, t: float) -> np.ndarray:
        """Activity of every fault at t, in the order of :attr:`flat`."""
        return self.table([t]).flags[0]

    def effectiveness(self, t: float) -> np.ndarray:
        """The true K(t) (B, n) (multiplicative part only), for comparing with k̂."""
        return self.table([t]).gain[0]
